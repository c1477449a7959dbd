"""``elsync tune``: config keys (gains) searched with Optuna on the batched engine, within the device limits.

:mod:`.study` runs a study, :mod:`.limits` measures a variant against the device limits, :mod:`.plot`
draws it, :mod:`.keys` is where the sweep's key syntax and delay variants come from. Optuna is the
optional extra ``tune``.
"""
