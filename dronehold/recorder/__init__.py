"""Flight recording (MCAP), replay into the pipeline, and the `log` tools."""
