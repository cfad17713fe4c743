"""Composed experiments, one module per job (the run commands in commands/run.py drive them).

    catalogue.py   what can be run: flow variants, arms, experiments, the flow spec of a variant
    checks.py      what a run needs, checked before any long work (SetupError lists every problem)
    factories.py   the objects a run is made of: flow pipelines, the closed-loop agent, envs, threads
    stages.py      Experiment: the resumable stages of one run folder, from extraction to evaluation
"""
