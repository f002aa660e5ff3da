"""The studies: the paper's two parameter-error studies and the cart-pendulum swing-up.

[`registry`][asap.studies.registry] finds a study by name (what ``asap reproduce``, ``asap
sweep`` and ``asap bench`` use). A parameter-error study is a spec (the system:
[`spec`][asap.studies.spec]) and a configuration ([`settings`][asap.studies.settings]); its runs
([`cases`][asap.studies.cases]) are simulated in batches and written by
[`runner`][asap.studies.runner], measured by [`metrics`][asap.studies.metrics], tabulated by
[`report`][asap.studies.report] and drawn by [`figures`][asap.studies.figures]. Each study's own
file ([`glider`][asap.studies.glider], [`fish`][asap.studies.fish],
[`cart_pendulum`][asap.studies.cart_pendulum]) holds its constants, its spec and the reading of
its results against the paper.
"""
