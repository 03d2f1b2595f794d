"""ripdash core: Robust Imitative Planning (RIP) and AdaRIP on highway-env.

Its rooms stand on one another, each importing only those below it
(``tests/test_layers.py`` holds the order and checks every import)::

    names, errors       the shared names and the user-facing errors (no imports)
    world               the simulator: tasks, roads, traffic, the autopilot, observations
    loop                the one driving loop: the step record, Episode, the step table
    learn               the imitative models, their data, training, checkpoints
    plan                the planners and the RIP agents (operators, goal terms)
    adarip              AdaRIP: queries, the expert, the buffer, the fine-tune
    agents              the one factory: AgentSpec -> (agent, tracker)
    recording, bench    labelled recordings; the benchmark, its statistics and report
    cli                 the ``rip`` command

The library never imports the web app (``app``, beside ``cli`` on the top floor);
everything the dashboard shows is computed here.
"""

__version__ = "0.1.0"
