"""Storage: Parquet schemas, validated atomic reads and writes, the store, dataset ingestion."""
