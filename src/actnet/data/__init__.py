"""Datasets: features and labels, the recorder, the Parquet store, splits, CSV, statistics."""
