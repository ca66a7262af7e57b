"""`dronehold daemon`: the controller daemon (supervisor + one process per stage).

    dronehold daemon [--config FILE] [--set section.key=VALUE ...] [--stages a,b,...]
    dronehold daemon --join STAGE      # run one stage here, on a remote daemon's tcp bus

It never starts the simulator: point `[drone] host/ports` at a drone or at
`dronehold sim`. Stages: link, tracker, mapper, ekf, controller, api,
recorder; those in `[runtime] remote_stages` are left to another host (which
runs `--join`); the recorder is skipped when disabled or not installed.
Ground truth: with `[recorder] truth_endpoint` (the simulator's `[sim]
truth_endpoint`, which `dronehold demo` sets) the recorder process also
subscribes to the simulator's Truth PUB and records it — outside the bus, so no
pipeline stage can consume it; a non-loopback endpoint is refused at start-up.
Bad configuration, endpoints, keys or an address in use stop it at start-up
with one clear line (DroneholdError, printed by the CLI).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import logging
import tomllib

from dronehold import config
from dronehold.errors import ConfigError
from dronehold.transport import endpoints as paths
from dronehold.runtime.process import StageSpec, run_stage

log = logging.getLogger(__name__)

ORDER = ("link", "ekf", "controller", "tracker", "mapper", "api", "recorder")

# stage name -> (stage "module:Class", runner "module:Class"). The link is LinkCore + LinkIO.
STAGES: dict[str, tuple[str, str]] = {
    "link": ("dronehold.link.core:LinkCore", "dronehold.runtime.process:LinkRunner"),
    "tracker": ("dronehold.tracker.stage:TrackerStage", "dronehold.runtime.process:StageRunner"),
    "mapper": ("dronehold.mapper.stage:MapperStage", "dronehold.runtime.process:StageRunner"),
    "ekf": ("dronehold.ekf.stage:EkfStage", "dronehold.runtime.process:StageRunner"),
    "controller": ("dronehold.controller.stage:ControllerStage", "dronehold.runtime.process:StageRunner"),
    "api": ("dronehold.api.stage:ApiStage", "dronehold.api.server:ApiRunner"),
    "recorder": ("dronehold.recorder.stage:RecorderStage", "dronehold.runtime.process:StageRunner"),
}
REPLAY_LINK_RUNNER = "dronehold.recorder.replay:ReplayLinkRunner"


def spec_for(name: str) -> StageSpec:
    target, runner = STAGES[name]
    return StageSpec(name, target, runner)


def apply_overrides(settings: config.Settings, items: list[str]) -> config.Settings:
    """`section.key=VALUE` (VALUE in TOML syntax; bare words are strings)."""
    changes: dict[str, dict] = {}
    for item in items:
        name, sep, raw = item.partition("=")
        section, dot, key = name.strip().partition(".")
        if not sep or not dot or not key:
            raise ConfigError(f"--set {item!r}: expected section.key=VALUE")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        changes.setdefault(section, {})[key] = value
    for section in changes:
        if section not in config.SECTIONS:
            raise ConfigError(f"--set: unknown section [{section}]")
    raw_all = settings.to_dict()
    for section, body in changes.items():
        raw_all[section].update(body)
    return config.from_dict(raw_all, settings.source + " + --set")


def stage_specs(settings: config.Settings, only: list[str] | None = None) -> list[StageSpec]:
    names = list(only) if only else list(ORDER)
    unknown = [n for n in names if n not in STAGES]
    if unknown:
        raise ConfigError(f"unknown stage {unknown[0]!r} (stages: {', '.join(ORDER)})")
    bad_remote = [n for n in settings.runtime.remote_stages if n not in STAGES]
    if bad_remote:
        raise ConfigError(f"runtime.remote_stages: unknown stage {bad_remote[0]!r}")
    specs = []
    for name in names:
        if name in settings.runtime.remote_stages:
            log.info("%s runs on another host (runtime.remote_stages): not started here", name)
            continue
        module = STAGES[name][0].partition(":")[0]
        if name == "recorder" and not settings.recorder.enabled:
            log.info("recorder disabled ([recorder] enabled = false)")
            continue
        if importlib.util.find_spec(module) is None:
            if name == "recorder" and not only:
                log.info("recorder not installed (%s missing): flying without a recording", module)
                continue
            raise ConfigError(f"stage {name}: module {module} is not installed")
        if name == "recorder":
            from dronehold.recorder.stage import truth_endpoint
            if truth_endpoint(settings):        # a bad endpoint: one clear line now, not a restarting recorder
                log.info("recorder: ground truth from %s", settings.recorder.truth_endpoint)
        specs.append(spec_for(name))
    return specs


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold daemon", description="Run the controller daemon: one supervised process per stage over ZeroMQ.")
    ap.add_argument("--config", default=None, help="configuration file (default $DRONEHOLD_CONFIG, else the shipped configuration)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override one setting (repeatable)")
    ap.add_argument("--stages", default="", help="comma-separated subset of stages to run (default all)")
    ap.add_argument("--join", default="", metavar="STAGE", help="run only STAGE in the foreground, connected to the configured (tcp) bus")
    ap.add_argument("--seconds", type=float, default=0.0, help="stop (landing first) after this many seconds")
    ap.add_argument("--replay", default="", metavar="FILE", help="feed a recording to the pipeline instead of a drone")
    ap.add_argument("--slowdown", type=float, default=0.0, help="with --replay: real time x N (default [application] slowdown_times)")
    args = ap.parse_args(argv)
    settings = apply_overrides(config.load(args.config), args.set)
    if args.replay:
        from dronehold.recorder.replay import load_recording
        load_recording(args.replay)   # a clear error now rather than in the link process
    if args.join:
        if args.join not in STAGES:
            raise ConfigError(f"--join: unknown stage {args.join!r}")
        run_stage(spec_for(args.join), settings, paths.endpoints(settings))
        return 0
    from dronehold.runtime.supervisor import Supervisor
    only = [s.strip() for s in args.stages.split(",") if s.strip()] or None
    specs = stage_specs(settings, only)
    if args.replay:
        specs = [dataclasses.replace(s, runner=REPLAY_LINK_RUNNER, replay_file=str(args.replay),
                                     replay_slowdown=args.slowdown)
                 if s.name == "link" else s for s in specs]
    sup = Supervisor(settings, specs)
    sup.install_signals()
    sup.start()
    eps = sup.endpoints
    log.info("daemon up: api %s, telemetry %s, bus %s / %s", eps["api"], eps["telemetry"], eps["bus_sub"], eps["bus_pub"])
    sup.run(args.seconds or None)
    return 0
