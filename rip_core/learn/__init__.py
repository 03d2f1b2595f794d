"""Learning the imitative prior q(y|x): the models (``models``: one model, the stacked
ensemble, MC dropout; ``gru_kernel``: their fused decoder; ``baselines``: CIL), their
demonstrations (``data``), training (``train``) and checkpoints (``checkpoint``).

It imports ``world`` and ``loop`` (and names, errors), never a planner: planning on
these models is ``rip_core.plan``'s, judging them offline is ``rip_core.bench``'s."""
