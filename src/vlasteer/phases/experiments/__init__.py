"""The evaluate stage's experiments, one module each; ``phases/evaluate.py`` runs the methods and calls them.

- ``common``: the shared pieces (combinations, pooled success cells, ``Episodes`` records).
- ``e1_success``: success by condition, perturbation and task for every method.
- ``e2_compose``: the Compose tasks.
- ``e3_scaling``: RFT against VLA-SFT by fine-tuning data (its own rollouts and training).
- ``e4_refusal``: NR/RFT/CP success, confusion matrices, the α sweep, success against FPR.
- ``e5_ablation``: the search ablation (replay of each variant's ℓ*); ``e5_distilled`` distils each variant.
- ``e6_latency``: latency per replan step, synchronous and asynchronous steering.
- ``e7_length``: mean length of successful episodes.
- ``e8_search``: search efficiency (this run's searches and the shipped benchmark results in ``data/``).

E1, E2, E4 and E7 read the evaluate stage's rollouts; E3, E5, E6 and E8 run or read their own.
"""
