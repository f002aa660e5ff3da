"""The studies: the paper's two parameter-error studies and the cart-pendulum swing-up.

:mod:`~asap.studies.registry` finds a study by name (what ``asap reproduce``, ``asap
sweep`` and ``asap bench`` use). A parameter-error study is a spec (the system:
:mod:`~asap.studies.spec`) and a configuration (:mod:`~asap.studies.settings`); its runs
(:mod:`~asap.studies.cases`) are simulated in batches and written by
:mod:`~asap.studies.runner`, measured by :mod:`~asap.studies.metrics`, tabulated by
:mod:`~asap.studies.report` and drawn by :mod:`~asap.studies.figures`. Each study's own
file (:mod:`~asap.studies.glider`, :mod:`~asap.studies.fish`,
:mod:`~asap.studies.cart_pendulum`) holds its constants, its spec and the reading of
its results against the paper.
"""
