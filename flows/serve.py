"""Serving the benchmark flow as a scheduled deployment on a Prefect server."""

from __future__ import annotations

from prefect import serve

from flows.benchmark import benchmark_flow


def deployment(name: str, config: str, config_text: str, store: str, cron: str | None) -> object:
    """The benchmark deployment: the config's TOML as it is now, on a cron schedule."""
    return benchmark_flow.to_deployment(
        name=name, cron=cron,
        parameters={"config": config, "config_text": config_text, "store": store},
        description=f"lt3d benchmark {config} into {store}",
        tags=["lt3d", "benchmark"],
    )


def serve_benchmark(name: str, config: str, config_text: str, store: str, cron: str) -> None:
    """Register the deployment and serve it (blocks; runs scheduled and triggered runs)."""
    serve(deployment(name, config, config_text, store, cron))  # type: ignore[arg-type]
