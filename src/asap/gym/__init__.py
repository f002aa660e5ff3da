"""asap in Gymnasium's world: controllers on environments, and the robots as environments.

Needs the ``gym`` extra (``pip install "asap[gym]"``: Gymnasium and MuJoCo); ``import asap``
does not import it.

* [`run_episodes`][asap.gym.loop.run_episodes] drives any Gymnasium environment with
  [`SAC`][asap.controller.SAC], [`AdaptiveSAC`][asap.adaptive.AdaptiveSAC] or any
  [`Controller`][asap.controller.Controller], given a map from observations to the model's
  state, and returns one [`SimulationResult`][asap.simulation.result.SimulationResult] per
  episode, with the rewards and the return. The controller's ``ts`` must be the
  environment's step.
* [`ModelEnv`][asap.gym.envs.ModelEnv] makes an environment of an asap model and cost;
  [`CartPendulumEnv`][asap.gym.envs.CartPendulumEnv], [`GliderEnv`][asap.gym.envs.GliderEnv]
  and [`RoboticFishEnv`][asap.gym.envs.RoboticFishEnv] are the library's robots, registered
  when this package is imported as ``asap/CartPendulum-v0``, ``asap/Glider-v0`` and
  ``asap/RoboticFish-v0``.

An environment is not a plant of [`asap.simulate`][asap.simulation.closed_loop.simulate]: it
sets its own initial state, time and episode length. A plant written as a JAX step function
is: [`asap.simulation.DiscretePlant`][asap.simulation.plant.DiscretePlant].
"""

import gymnasium

from asap.gym.envs import CartPendulumEnv, GliderEnv, ModelEnv, RoboticFishEnv
from asap.gym.loop import EnvironmentPlant, environment_step, run_episodes

ENVIRONMENTS = {
    "asap/CartPendulum-v0": ("asap.gym.envs:CartPendulumEnv", 600),
    "asap/Glider-v0": ("asap.gym.envs:GliderEnv", 4000),
    "asap/RoboticFish-v0": ("asap.gym.envs:RoboticFishEnv", 1800),
}
"""The registered ids: entry point and episode length in steps."""

for _id, (_entry_point, _steps) in ENVIRONMENTS.items():
    if _id not in gymnasium.registry:
        gymnasium.register(id=_id, entry_point=_entry_point, max_episode_steps=_steps)

__all__ = [
    "ENVIRONMENTS",
    "CartPendulumEnv",
    "EnvironmentPlant",
    "GliderEnv",
    "ModelEnv",
    "RoboticFishEnv",
    "environment_step",
    "run_episodes",
]
