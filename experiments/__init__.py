"""Research scripts, training pipelines and benchmark tables, with their reports (``experiments/reports/``).

Not shipped and imported by nothing: they may run anything below them (training with ``finetune``,
benchmarks with ``sitl``). ``models/zoo/`` holds only what ships: the bundled models, their cards and their
rehearsal sets.
"""
