"""Experiment drivers of asap-jax (host side: files, command lines, reports).

presets    PipelineConfig, EnvParamsOverrides, preset(), resolve()
highway    python -m experiments.highway: the pipeline's command line
pipeline   run directory, Context, run_pipeline
stages     the pipeline's stages 1-6
artifacts  the stages' cached files: fingerprints, validation
memory     memory every stage needs, checked at start-up
compare    python -m experiments.compare: run_suite and its command line
suites     methods, suites, budgets
arena      training and evaluating one method of a suite
claims     the paper's claims, checked against a suite's results
report     the three-stage ranking, curves and report.md
evaluate   python -m experiments.evaluate: a saved agent on fresh seeds
"""
