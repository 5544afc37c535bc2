"""The session's outputs beyond the CSV/parquet recording: the channels and their schemas,
MCAP files, the live view (Foxglove WebSocket), export between formats, the HTML report."""
