"""Every option that more than one command takes, declared here once: the flag, its type and
its help, as a typer ``Annotated`` type a command's signature names (``rig: Rig = DEFAULT_RIG``).

The flags, their help texts and defaults are a public contract. Where two commands say the
same thing, they share one type; where a command words its help for itself (``--seed`` is the
run's noise seed, the scan's, a source node's), each wording is its own type here, beside the
others of its flag, named after the command (``SeedNode``). The default stays in the signature
(typer takes it from there), from the constants below where commands share it. An option only
one command takes stays in that command's module.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from positioner.bus.security import DEFAULT_LISTEN
from positioner.datasets.channels import DEFAULT_RIG

DEFAULT_CONNECT = DEFAULT_LISTEN  # a client's router: where `positioner router` listens


def _option(flag: str, text: str) -> typer.models.OptionInfo:
    return typer.Option(flag, help=text)


# --------------------------------------------------------------------------------- the bus

# --connect: the router a command uses
Connect = Annotated[str | None, _option(
    "--connect", "use the router at this endpoint instead of starting one")]  # run, replay
ConnectCalibrate = Annotated[str | None, _option(
    "--connect", "scan over the router at this endpoint; with --from, publish the record "
                 "there on `calibration`")]
ConnectMonitor = Annotated[str, _option(
    "--connect", "router endpoint, e.g. tcp/192.168.1.20:7447")]
ConnectNode = Annotated[str | None, _option(
    "--connect", f"router endpoint (default {DEFAULT_CONNECT})")]

# --listen: the router a command starts
ListenRun = Annotated[str | None, _option(
    "--listen", "endpoint of the router this run starts (default: a free loopback port)")]
ListenReplay = Annotated[str | None, _option(
    "--listen", f"endpoint of the router replay starts (default {DEFAULT_LISTEN})")]
ListenView = Annotated[str, _option(
    "--listen", "HOST:PORT the page is served on (port 0: a free one); beyond loopback it asks "
                "for --user and the password of --password-file")]
ListenRouter = Annotated[list[str] | None, _option(
    "--listen", f"endpoint to listen on (repeatable); default: the config's, else "
                f"{DEFAULT_LISTEN}")]

# --user, --password-file, --tls-ca, --tls-cert, --tls-key: a client's login at the router
UserMonitor = Annotated[str | None, _option(
    "--user", "Zenoh user (a monitor or operator role on the router)")]
UserNode = Annotated[str | None, _option(
    "--user", "Zenoh user name, for a router that asks for credentials")]
UserReplay = Annotated[str | None, _option(
    "--user", "user name at the router (with --password-file)")]
PasswordFile = Annotated[Path | None, _option(
    "--password-file", "file whose first line is the password of --user")]  # monitor, node
PasswordFileReplay = Annotated[Path | None, _option(
    "--password-file", "file whose first line is the password")]
TlsCa = Annotated[Path | None, _option(
    "--tls-ca", "tls/ endpoints: the CA that signed the router's certificate")]
TlsCertMonitor = Annotated[Path | None, _option(
    "--tls-cert", "tls/ endpoints: this client's certificate (mTLS)")]
TlsCertNode = Annotated[Path | None, _option(
    "--tls-cert", "tls/ endpoints: this node's certificate (mTLS)")]
TlsKey = Annotated[Path | None, _option("--tls-key", "tls/ endpoints: the key of --tls-cert")]

# --rig: the rig's name in the key space (positioner/<rig>/...)
Rig = Annotated[str, _option("--rig", "rig name in the key space")]  # run, calibrate, monitor
RigNode = Annotated[str | None, _option(
    "--rig", f"rig name in the key space (default {DEFAULT_RIG})")]
RigReplay = Annotated[str | None, _option(
    "--rig", "publish under this rig (default: the recording's)")]

# --rig-driver: the rig's I/O (nodes.rig): the simulator, or a lab's DAQ driver
RigDriverRun = Annotated[str, _option(
    "--rig-driver", "the rig's I/O: a driver of the entry-point group positioner.rigs (sim: "
                    "the simulator), or a module:Class path")]
RigDriverNode = Annotated[str | None, _option(
    "--rig-driver", "the rig's I/O (source): a positioner.rigs driver (default sim, the "
                    "simulator), or a module:Class path")]

# --loop-link: the source-controller link (DESIGN.md section 4)
LoopLinkRun = Annotated[str, _option(
    "--loop-link", "the loop's link between source and controller: unix (a socket: one host) "
                   "or zenoh (a peer link, for a controller on another host)")]
LoopLinkNode = Annotated[str | None, _option(
    "--loop-link", "the loop's link (source, controller): unix (a socket on this host, the "
                   "default) or zenoh (the peer link on --loop, else the router)")]
LoopSocketNode = Annotated[Path | None, _option(
    "--loop-socket", "the unix link's socket, in a directory of this user's own (default: "
                     "one per rig in the temporary directory)")]
LoopSpinUs = Annotated[float | None, _option(
    "--loop-spin-us", "the unix link's wait: spin this long on a non-blocking receive before "
                      "sleeping (CPU for latency; default 0)")]

PublishBatch = Annotated[int | None, _option(
    "--publish-batch", "samples of each 1 kHz channel per put on the bus (one batch message on "
                       "<channel>/batch, unpacked for every subscriber; held at most 20 ms); 1: a "
                       "message per sample on the channel's own key; default 50 in lockstep "
                       "(~3x faster), 1 in realtime")]

# --wait-for: nodes (liveliness names) to wait for
WaitForNode = Annotated[str | None, _option(
    "--wait-for", "comma-separated nodes this node waits for: the source before sample 0, the "
                  "controller and the calibrator before their first put")]
WaitForReplay = Annotated[str, _option(
    "--wait-for", "comma-separated nodes (liveliness names, e.g. logger,controller) to wait "
                  "for before the first message")]

# ------------------------------------------------------------------------ what a run does

InProcessRun = Annotated[bool, _option(
    "--in-process", "run every node in this process over the in-memory bus")]
InProcessCalibrate = Annotated[bool, _option(
    "--in-process", "run the scan in this process over the in-memory bus")]

SeedRun = Annotated[int, _option("--seed", "noise seed (same seed, same run)")]
SeedCalibrate = Annotated[int, _option("--seed", "noise seed of the simulated scan")]
SeedNode = Annotated[int | None, _option("--seed", "noise seed (source)")]
SeedStudy = Annotated[int | None, _option(
    "--seed", "tolerance: the noise seed of every run (default 0)")]

StageSeedRun = Annotated[int, _option(
    "--stage-seed", "the simulated build: Hall offsets, gains, sensor places, rotations and "
                    "heights drawn within their tolerances from this seed (0: the build of "
                    "every run before tolerances were drawn)")]
StageSeedCalibrate = Annotated[int, _option(
    "--stage-seed", "the simulated build to calibrate (tolerances drawn from this seed; 0: the "
                    "build of every earlier run)")]
StageSeedNode = Annotated[int | None, _option(
    "--stage-seed", "the simulated build: its tolerances drawn from this seed (source; "
                    "calibrator: recorded in its records)")]

DecoderRun = Annotated[str, _option(
    "--decoder", "Hall decoder: paper (Section III) or quadrature (better)")]
DecoderCalibrate = Annotated[str, _option(
    "--decoder", "decoder that drives the scan on the datasheet record")]
DecoderNode = Annotated[str | None, _option(
    "--decoder", "paper or quadrature (controller; default quadrature)")]
DecoderStudy = Annotated[str | None, _option(
    "--decoder", "tolerance: the Hall decoder under study, paper or quadrature (default); "
                 "every run's scan is driven by quadrature")]

ExperimentNode = Annotated[str | None, _option(
    "--experiment", "experiment or suite (source, controller; default paper)")]
ExperimentStudy = Annotated[list[str] | None, _option(
    "--experiment", "tolerance: the experiment each rig runs after its calibration (repeat "
                    "for several; default step-x)")]

ScanCalibrate = Annotated[str, _option(
    "--scan", "the scan experiment (name or TOML with figures = [\"calibration\"])")]
ScanStudy = Annotated[str | None, _option(
    "--scan", "tolerance: the calibration scan of every run (name or TOML with figures = "
              "[\"calibration\"]; default calibration-scan)")]

DurationRun = Annotated[float | None, _option("--duration", "override the experiment's duration, s")]
DurationNode = Annotated[float | None, _option("--duration", "override, s")]

TruthRun = Annotated[str, _option("--truth", "on|off: publish the simulator's truth/pose")]
TruthCalibrate = Annotated[str, _option(
    "--truth", "on|off: the simulator publishes truth/pose (used only to score the fit, never "
               "by it)")]
TruthNode = Annotated[str | None, _option(
    "--truth", "on|off: publish truth/pose (source; a real rig cannot)")]

ModeRun = Annotated[str, _option(
    "--mode", "lockstep (deterministic, faster than real time) or realtime")]
ModeNode = Annotated[str | None, _option(
    "--mode", "lockstep (default) or realtime (source, controller)")]

WatchdogRun = Annotated[float, _option(
    "--watchdog-ms", "source: no command for this long -> safe state")]
WatchdogNode = Annotated[float | None, _option(
    "--watchdog-ms", "no command for this long -> safe state (source; default 20)")]

TiltGainRun = Annotated[float | None, _option(
    "--tilt-gain", "scale of the tilt loops (eqs. 15-16); default 1, or 0.3 in realtime, where "
                   "the loop latency leaves eq. 16 unstable")]
TiltGainNode = Annotated[float | None, _option(
    "--tilt-gain", "scale of the tilt loops' gains, eqs. 15-16 (controller; default 1, 0.3 in "
                   "realtime)")]

CalibrationRun = Annotated[Path | None, _option(
    "--calibration", "calibration record (TOML); default: the newest for the rig in "
                     "calibrations/, else the datasheet record")]
CalibrationNode = Annotated[Path | None, _option(
    "--calibration", "calibration record TOML (controller, calibrator)")]

# ------------------------------------------------------------------- files in and out

ConfigNode = Annotated[Path | None, _option(
    "--config", "the run's config (TOML, as the launcher writes it): every setting of the "
                "node; the options below are for a node started by hand")]
ConfigRouter = Annotated[Path | None, _option(
    "--config", "router config TOML: listen, users with roles (node, monitor, operator), TLS; "
                "see the README")]

OutRun = Annotated[Path | None, _option(
    "--out", "MCAP file to write (default runs/<name>-<UTC time>.mcap)")]
OutCalibrate = Annotated[Path | None, _option(
    "--out", "record to write (default calibrations/<rig>-<UTC time>.toml)")]
OutStudy = Annotated[Path | None, _option(
    "--out", "the study's directory: runs.parquet, percentiles.csv, PNGs (default "
             "studies/<name>); a study there already resumes")]
OutNode = Annotated[Path | None, _option(
    "--out", "MCAP file (logger); calibration record TOML (calibrator)")]

RecordingCalibrate = Annotated[Path | None, _option(
    "--recording", "MCAP of the scan (default runs/<scan>-<UTC time>.mcap)")]
RecordingNode = Annotated[Path | None, _option(
    "--recording", "the run's recording, named in fitted records (calibrator)")]

PlotAnalyze = Annotated[Path | None, _option(
    "--plot", "write the figures (PNG) into this directory")]
PlotCalibrate = Annotated[Path | None, _option(
    "--plot", "write Lissajous and residual PNGs into this directory")]

JsonAnalyze = Annotated[bool, _option("--json", "print JSON instead of a table")]
JsonRuns = JsonAnalyze  # runs, runs index, runs compare, runs sql: the same words
JsonMonitor = Annotated[bool, _option("--json", "print JSON, not a table")]

# --rerun: a file to write in analyze, a live viewer in monitor
RerunAnalyze = Annotated[Path | None, _option(
    "--rerun", "write the poses, their error and the events to this .rrd file (open with "
               "`rerun FILE.rrd`); for a recording of more than 120 000 estimates, each "
               "series is the min and max of every N samples (N said in its output)")]
RerunMonitor = Annotated[bool, _option("--rerun", "stream to a spawned Rerun viewer as well")]

# --seconds: how long a watching command runs
Seconds = Annotated[float | None, _option(
    "--seconds", "stop after this long (default: until Ctrl-C)")]  # monitor, view
