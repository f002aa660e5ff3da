"""The paper's online discrete RLS (15)-(17) run over the real runs, against the batch fit.

[`fish_rls_convergence`][asap.identification.online_rls.fish_rls_convergence] feeds the runs, one
after the other, to [`asap.estimation.OnlineEstimator`][asap.estimation._online.OnlineEstimator] on
the fish's linear parameterisation (36)-(38) (one RLS per velocity equation), and records how its
estimates approach the output-error batch fit and its own least-squares target;
[`rls_report`][asap.identification.online_rls.rls_report] puts that in
numbers (``rls.json``) and [`plot_rls`][asap.identification.online_rls.plot_rls] in a figure.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from asap.estimation import DiscreteRLS, LinearParameterisation, OnlineEstimator, default_normaliser
from asap.identification.fish_data import RunBatch, load_fish_runs, lowpass
from asap.identification.output_error import OutputErrorProblem
from asap.identification.scoring import score
from asap.models.robotic_fish import FISH_LUMPED_PARAMS, OMEGA_A_DATA, robotic_fish
from asap.plotting import pyplot, save_figure


def fish_rls_convergence(
    data_dir: str | os.PathLike,
    params: dict[str, float] | Sequence[float] | None = None,
    *,
    theta0: Sequence[float] | None = None,
    p0: float = 1e8,
    pole: float = 1.0,
    omega_a: float = OMEGA_A_DATA,
    smooth: bool = True,
    cutoff_hz: float = 0.7,
) -> dict:
    """Run the paper's discrete RLS (15)-(17) over the real runs, one after the other.

    The estimator is [`asap.estimation.OnlineEstimator`][asap.estimation._online.OnlineEstimator] on
    the robotic fish's linear parameterisation (36)-(38): one RLS per velocity equation (4 + 4 + 3
    lumps), regression filters ``s/(s+a)``, ``1/(s+a)``, ``P(0) = p0 I``. The runs are fed in
    sequence, each under its constant virtual input; between runs a non-finite sample
    unprimes the filters so that each run restarts them at its own first state, while
    ``theta`` and ``P`` carry over.

    Parameters
    ----------
    data_dir:
        The runs (see [`load_fish_runs`][asap.identification.fish_data.load_fish_runs]).
    params:
        The batch (output-error) fit to compare with; default the fish's defaults,
        `asap.models.robotic_fish.FISH_LUMPED_PARAMS`.
    theta0:
        Initial estimates; default ``0.5 * params`` (the paper's ``(1 - zeta) theta*``,
        ``zeta = 50 %``).
    p0:
        ``P(0) = p0 I``; the paper's fish study uses ``1e8``.
    pole:
        Filter pole ``a`` (rad/s).
    omega_a:
        Flapping frequency of the runs (rad/s).
    smooth:
        Feed the velocities low-passed at ``cutoff_hz`` (zero phase) instead of raw: the
        tail-beat wobble is no part of the averaged model.
    cutoff_hz:
        Cutoff of that low-pass (Hz).

    Returns
    -------
    dict
        ``names`` (lump names), ``time`` (``(K,)`` cumulative data time, s),
        ``run_start`` (index of each run's first sample), ``runs`` (names),
        ``estimates`` (``(K, 11)`` after each sample), ``batch_fit`` (the output-error
        parameters), ``batch_ls`` (the weighted least-squares solution of the very
        regression the RLS sees, which it must reach), ``error_to_batch_fit`` and
        ``error_to_batch_ls`` (``(K, 3)``: per equation, ``|theta_k - ref| / |ref|``
        over that equation's lumps), ``final`` (the last estimate) and ``settings``.
    """
    runs = load_fish_runs(data_dir)
    system = robotic_fish(FISH_LUMPED_PARAMS if params is None else params, omega_a)
    ref = np.asarray(system.params)
    theta0 = 0.5 * ref if theta0 is None else np.asarray(theta0, dtype=np.float64)
    dt = float(np.median(np.concatenate([np.diff(r.t) for r in runs])))
    lp = LinearParameterisation(system, rows=("v1", "v2", "omega"))
    estimator = OnlineEstimator(lp, DiscreteRLS(lp.n_unknown, p0=p0), ts=dt, pole=pole)

    # one sequence: each run, then a NaN sample that unprimes the filters
    xs, us, starts, times = [], [], [], []
    clock = 0.0
    for run in runs:
        vel = lowpass(run.velocities, 1.0 / dt, cutoff_hz) if smooth else run.velocities
        starts.append(sum(len(x) for x in xs))
        xs.append(np.concatenate([run.pose, vel], axis=1))
        us.append(np.repeat(run.virtual_inputs[None], len(run.t), axis=0))
        times.append(clock + run.t - run.t[0])
        clock = times[-1][-1] + dt
        xs.append(np.full((1, 6), np.nan))
        us.append(us[-1][:1])
        times.append(np.array([clock]))
    x_seq = jnp.asarray(np.concatenate(xs))
    u_seq = jnp.asarray(np.concatenate(us))

    def body(carry, xu):
        state, fstate = carry
        x, u = xu
        state = estimator.update(state, x, u)
        fstate, z, phi_f, valid = estimator.filter.step(fstate, x, u, state.base)
        return (state, fstate), (estimator.estimate(state), z, phi_f, valid)

    carry0 = (estimator.init(theta0), estimator.filter.init())
    _, (est, z, phi_f, valid) = jax.lax.scan(jax.jit(body), carry0, (x_seq, u_seq))
    est, z, phi_f, valid = (np.asarray(a) for a in (est, z, phi_f, valid))
    keep = np.isfinite(np.asarray(x_seq)).all(axis=1)  # drop the separators

    # the RLS's own target: its weighted least squares (weights 1/m) plus the prior
    batch_ls = np.array(theta0, dtype=np.float64)
    for g in lp.groups:
        (row,) = g.rows
        cols = np.asarray(lp.unknown)[list(g.params)]
        ph = phi_f[valid][:, row][:, list(g.params)]
        zz = z[valid][:, row]
        m = np.asarray(jax.vmap(default_normaliser)(jnp.asarray(ph)))
        gram = (ph / m[:, None]).T @ ph + np.eye(len(cols)) / p0
        rhs = (ph / m[:, None]).T @ zz + theta0[cols] / p0
        batch_ls[cols] = np.linalg.solve(gram, rhs)

    def rel_err(reference):
        out = []
        for g in lp.groups:
            cols = np.asarray(lp.unknown)[list(g.params)]
            num = np.linalg.norm(est[:, cols] - reference[cols], axis=1)
            out.append(num / max(np.linalg.norm(reference[cols]), 1e-300))
        return np.stack(out, axis=1)

    names = list(system.param_names)
    return {
        "names": names,
        "time": np.concatenate(times)[keep],
        "run_start": np.asarray(starts) - np.arange(len(starts)),
        "runs": [r.name for r in runs],
        "estimates": est[keep],
        "batch_fit": dict(zip(names, ref.tolist(), strict=True)),
        "batch_ls": dict(zip(names, batch_ls.tolist(), strict=True)),
        "error_to_batch_fit": rel_err(ref)[keep],
        "error_to_batch_ls": rel_err(batch_ls)[keep],
        "final": dict(zip(names, est[-1].tolist(), strict=True)),
        "settings": {
            "p0": p0,
            "pole": pole,
            "omega_a": omega_a,
            "smooth": smooth,
            "cutoff_hz": cutoff_hz,
            "dt": dt,
            "theta0": theta0.tolist(),
        },
    }


def rls_report(conv: dict, batch: RunBatch, problem: OutputErrorProblem) -> dict:
    """What ``rls.json`` holds: the online RLS against the batch fit, in numbers.

    Parameters
    ----------
    conv:
        [`fish_rls_convergence`][asap.identification.online_rls.fish_rls_convergence]'s result on
        the runs of ``batch``.
    batch:
        The runs.
    problem:
        Their compiled simulations, to score each parameter set's predictions.

    Returns
    -------
    dict
        Besides ``conv``'s settings, the three parameter sets (``batch_fit``,
        ``batch_ls``: the RLS's own least-squares target, ``final``) and ``theta0``:
        ``final_error_to_batch_fit`` and ``final_error_to_batch_ls`` (per equation
        (36)-(38), ``|theta - ref| / |ref|``), ``after_each_run`` (those errors after
        each run, in the order fed) and ``prediction``: the pooled NRMSE of simulated
        against measured runs (as in ``identification.json``) for the batch fit, the
        final RLS estimate and ``theta0`` (not finite where a simulation diverges;
        ``null`` in the file). ``trajectory`` keeps the estimates about once a second of
        data.
    """
    names = conv["names"]
    ends = [int(i) - 1 for i in conv["run_start"][1:]] + [len(conv["time"]) - 1]
    x0 = jnp.asarray(batch.x0)

    def predict(theta: dict | Sequence[float]) -> dict:
        th = [theta[k] for k in names] if isinstance(theta, dict) else list(theta)
        p = jnp.asarray(np.concatenate([np.asarray(th, dtype=np.float64), [0.0, 0.0]]))
        sim = np.asarray(problem.simulate(p, x0))
        pooled = score(batch, sim).pooled
        return {k: float(v) for k, v in pooled.items() if k.startswith("nrmse")}

    step = max(1, int(round(1.0 / conv["settings"]["dt"])))
    keep = np.unique(np.r_[np.arange(0, len(conv["time"]), step), ends])
    return {
        "description": (
            "The paper's discrete RLS (15)-(17), P(k+1) form, m = 1 + phi^T phi, one "
            "estimator per equation (36)-(38), fed the runs one after the other (filters "
            "restarted per run, theta and P carried over). batch_ls is the weighted least "
            "squares of the very regression it sees, which it must reach; batch_fit the "
            "output-error fit of identification.json. Errors: |theta - ref| / |ref| over "
            "each equation's lumps."
        ),
        "settings": conv["settings"],
        "names": names,
        "equations": ["v1 (36)", "v2 (37)", "omega (38)"],
        "theta0": dict(zip(names, conv["settings"]["theta0"], strict=True)),
        "batch_fit": conv["batch_fit"],
        "batch_ls": conv["batch_ls"],
        "final": conv["final"],
        "final_error_to_batch_fit": [float(e) for e in conv["error_to_batch_fit"][-1]],
        "final_error_to_batch_ls": [float(e) for e in conv["error_to_batch_ls"][-1]],
        "after_each_run": [
            {
                "run": name,
                "time_s": float(conv["time"][k]),
                "error_to_batch_fit": [float(e) for e in conv["error_to_batch_fit"][k]],
                "error_to_batch_ls": [float(e) for e in conv["error_to_batch_ls"][k]],
            }
            for name, k in zip(conv["runs"], ends, strict=True)
        ],
        "prediction": {
            "batch_fit": predict(conv["batch_fit"]),
            "rls_final": predict(conv["final"]),
            "theta0": predict(conv["settings"]["theta0"]),
        },
        "trajectory": {
            "time_s": [float(t) for t in conv["time"][keep]],
            "estimates": [[float(v) for v in row] for row in conv["estimates"][keep]],
        },
    }


def plot_rls(path: Path, conv: dict) -> list[str]:
    """The online estimates against the batch fit, over the data time.

    Top, one panel per equation (36)-(38): each lump over its batch-fit value. Bottom:
    the relative errors to the batch fit and to the RLS's own least-squares target.
    Thin grey lines mark the boundaries between runs.

    Parameters
    ----------
    path:
        The figure's path, without or with a suffix (PNG and SVG are written).
    conv:
        [`fish_rls_convergence`][asap.identification.online_rls.fish_rls_convergence]'s result.

    Returns
    -------
    list of str
        The file names written.
    """
    plt = pyplot()
    t = conv["time"]
    est = conv["estimates"]
    names = conv["names"]
    fit = np.array([conv["batch_fit"][k] for k in names])
    groups = (("v1 (36)", range(0, 4)), ("v2 (37)", range(4, 8)), ("omega (38)", range(8, 11)))
    fig, axes = plt.subplots(2, 3, figsize=(14, 6.5), sharex=True)
    starts = t[np.asarray(conv["run_start"][1:], dtype=int)]
    for g, (title, idx) in enumerate(groups):
        top, bottom = axes[0, g], axes[1, g]
        for j in idx:
            top.plot(t, est[:, j] / fit[j], lw=0.8, label=names[j])
        top.axhline(1.0, color="k", lw=0.6)
        top.set_yscale("symlog", linthresh=1.0)
        top.set_title(f"{title}: theta(t) / batch fit", loc="left", fontsize="medium")
        top.legend(fontsize="x-small", ncol=2)
        bottom.semilogy(t, conv["error_to_batch_fit"][:, g], lw=0.9, label="to the batch fit")
        bottom.semilogy(
            t, conv["error_to_batch_ls"][:, g], lw=0.9, label="to its own least squares"
        )
        bottom.set_xlabel("data time, runs one after the other (s)")
        # its own least squares is reached at the last sample (to round-off, 1e-11 or
        # so): clipped, so that the way there stays readable
        bottom.set_ylim(1e-3, None)
        bottom.legend(fontsize="x-small")
        for ax in (top, bottom):
            for s in starts:
                ax.axvline(s, color="0.85", lw=0.4, zorder=0)
    axes[1, 0].set_ylabel("|theta - ref| / |ref|")
    fig.suptitle(
        f"online discrete RLS over the real runs (P(0) = {conv['settings']['p0']:g} I, "
        "theta(0) = half the batch fit)",
        fontsize="medium",
    )
    fig.tight_layout()
    written = save_figure(fig, path)
    plt.close(fig)
    return [p.name for p in written]
