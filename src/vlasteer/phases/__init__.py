"""The pipeline's stages, each a ``main(argv)`` over one run directory.

D_exp → narrate → sft → search → rft → fit-head → calibrate → evaluate → report. ``rundir`` is the run
directory's layout, ``presets`` the one ``PipelineConfig`` every stage reads, ``pipeline`` runs them all.
See ``docs/pipeline.md``.
"""
