"""The operator side of the daemon: `stage` (ApiStage: validates operator
requests, aggregates telemetry), `server` (the ROUTER/PUB sockets of the api
process). CURVE keys and the bind helpers are `dronehold.transport`."""
