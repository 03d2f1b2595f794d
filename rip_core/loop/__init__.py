"""The loop: ``types`` (``PlanResult``, ``StepRecord``, the agent protocols),
``episode`` (``Episode``, the one stepping loop) and ``schema`` (the one step table,
``step_row(record)``). Import from the submodules: ``types`` needs numpy only, so the
layers below the loop can use it without importing ``Episode``."""
