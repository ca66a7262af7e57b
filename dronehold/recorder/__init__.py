"""Flight recording (MCAP: `mcapfile`, the recorder process `stage`), the
replay source and link that feed a recording back into the pipeline (`replay`),
and the `log` tools (`logtool`). The `dronehold replay` command is
`dronehold.app.replay`."""
