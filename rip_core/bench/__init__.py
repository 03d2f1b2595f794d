"""The benchmark and its science: running (task, method, trial) episodes and storing
their tables (``runner``, ``executors``), the statistics of every figure (``stats``),
``rip report`` (``report``), the offline evaluation of the models (``offline``,
``offline_plots``), AdaRIP's experiments (``adaptation``) and the tracker's
measurements (``tracking``).

It may import every room below it (``agents``, ``adarip``, ``plan``, ``learn``,
``loop``, ``world``; names, errors), not its peer ``recording``, nor ``cli`` or
``app``."""
