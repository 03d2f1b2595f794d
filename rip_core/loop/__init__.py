"""The loop: ``types`` (``PlanResult``, ``StepRecord``, the agent protocols),
``episode`` (``Episode``, the one stepping loop) and ``schema`` (the one step table,
``step_row(record)``).

It imports ``world`` (and names, errors) only; every room above drives it and reads
its record. Import from the submodules: ``types`` needs numpy only, so the planners
build ``PlanResult`` without importing ``Episode``."""
