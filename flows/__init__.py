"""Prefect 3 flows: one per stage and ``benchmark``, which chains them as subflows.

Flows only wire: every task calls one lt3d stage function with steps, upstream results (keys and
small references) and the store root, never arrays. Caching is lt3d's (content keys), so every
task is ``NO_CACHE`` and results are not persisted by Prefect.
"""
