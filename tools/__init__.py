"""The `fleettrack` subcommands (installed as `fleettrack_tools`; see `fleettrack.cli`).

`COMMANDS` is what this package registers under the ``fleettrack.commands``
entry-point group: subcommand -> (module, one-line help), in the order `--help`
lists them. Modules are named relative to this package, so that it works under
its installed name and as `tools` in the checkout alike.
"""

_COMMANDS = {
    "montecarlo": ("montecarlo", "evaluate a scenario offline over N seeded runs"),
    "sweep": ("sweep", "parameter grid of Monte Carlo cells on Dask (or `sweep plot`)"),
    "up": ("up", "start the fleet (N companions + simulator) on loopback and score the run"),
    "netns": ("netns", "the namespaces of `up --netns` runs: list, cut, loss, rate, cleanup"),
    "compose": ("compose", "write the docker compose file for a fleet of N followers"),
    "score": ("score", "score a run from its tlog alone"),
    "tlog": ("tlog_info", "inspect a tlog capture (fleettrack tlog info FILE)"),
    "replay": ("replay", "play a tlog capture over UDP at its recorded timing"),
    "rerun": ("rerun", "feed a recorded run back through the core and diff"),
    "report": ("report", "render the paper's figures from a run, or a scale study's ratio-vs-N"),
    "inject": ("inject", "send a live fault command to a running fleet"),
    "watch": ("watch", "live terminal dashboard of a running fleet"),
    "web": ("web", "live view of a running fleet (or a replayed tlog) in a browser"),
    "keygen": ("keygen", "write a new MAVLink 2 signing key file for a fleet"),
    "demo": ("demo", "the main job: run paper.toml and print the summary"),
}

COMMANDS: dict[str, tuple[str, str]] = {
    name: (f"{__name__}.{module}", help_text) for name, (module, help_text) in _COMMANDS.items()
}
