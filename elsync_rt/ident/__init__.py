"""From a device to its model: excitation design and parameter estimation (``elsync excite``, ``elsync identify``).

    design.py     the excitation: Fourier coefficients minimizing the regressor's condition number (pure math)
    estimate.py   zero-phase filtered derivatives, weighted least squares, physical consistency (pure math)
    excite.py     the device-driving loop, its safety stops and log (the edge)
    logs.py       logs -> segments -> fit, and the table
    (the YAML model file, which configs take as ``params: FILE``, is elsync_rt.modelfile)

docs/identification.md explains the method and its limits.
"""
