"""Prefect flows: thin wiring of the stage functions in :mod:`lt3d` (added with orchestration).

Rules (shared spec style.md, section 1): flows pass references and small configs, never arrays;
retries only on I/O; no maths here. ``lt3d`` itself never imports Prefect.
"""
