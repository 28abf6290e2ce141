"""Machine Dr. cloud service: ingest, identify, tune, recommend, keep history."""
