"""The pipeline's stages, each a ``main(argv)`` over one run directory.

D_exp → narrate → sft → search → rft → fit-head → calibrate → evaluate → report. ``rundir`` is the run
directory's layout; ``schema`` (with ``schema_evaluate``) the one ``PipelineConfig`` every stage reads,
``presets`` its named sizes and ``snapshot`` how ``RUN/config.json`` is read back; ``pipeline`` runs them all.
See ``docs/pipeline.md``.
"""
