"""Planning with the imitative models (paper Sec. 3-4): the operators ⊕ that aggregate
the members and the goal terms log p(G|y) (``aggregate``, ``corridor``), the planners
that search for y* (``planners``; the gradient planner's loops ``fast`` and
``fast_numba``), and the agents that plan every decision (``agent``: RIP, DIM, CIL).

It imports ``learn`` (the models), ``loop.types`` (``PlanResult``) and ``world`` (and
names, errors); never AdaRIP, the agent factory, the benchmark or the CLI."""
