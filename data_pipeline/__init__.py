"""Data pipeline: ingest raw logs, label, encode, shard, and load with grain."""
