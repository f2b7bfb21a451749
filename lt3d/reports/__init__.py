"""Reports: DuckDB views over the store, the SQL files in ``sql/``, and the HTML report."""
