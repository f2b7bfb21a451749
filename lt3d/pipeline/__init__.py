"""The pipeline: idempotent stage functions, the benchmark config and the run registry.

Each stage function takes its inputs (references to upstream artifacts), its small config and
the store, returns a :class:`~lt3d.pipeline.stages.StageResult` naming its artifact, and
returns at once when that artifact exists. Prefect flows (``flows/``) only wire these.
"""
