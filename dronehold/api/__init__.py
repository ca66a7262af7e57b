"""The operator side of the daemon: `stage` (ApiStage: validates operator
requests, aggregates telemetry), `server` (the ROUTER/PUB sockets of the api
process) and `keys` (CURVE key pairs for network endpoints)."""
