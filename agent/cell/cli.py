"""`pickcell`: the command line of the cell. Each command's logic lives in its own module
(`run_*` functions callable from tests); this file only maps flags onto them, importing lazily so
that `pickcell --help` stays fast.

Logs go to stderr, data (JSON lines) to stdout. A user error prints one line on stderr and exits 2.
"""

from __future__ import annotations

import contextlib
import logging
import sys
from pathlib import Path
from typing import Annotated

import typer

from agent.vision.camera.factory import register_source
from schemas.errors import PickcellError


def _open_mock_source(arg: str, cfg: object) -> object:
    from agent.cell.world_camera import open_mock_source

    return open_mock_source(arg, cfg)  # type: ignore[arg-type]


# The simulation's camera (`mock:HOST[:PORT]`) renders the mock controller's world: it belongs to
# the cell tooling, not to the vision agent, which gets it through its source registry.
register_source("mock", _open_mock_source, "mock:HOST[:PORT]")  # type: ignore[arg-type]

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="pickcell: vision-guided pick-and-load for robot cells.")
schemas_app = typer.Typer(no_args_is_help=True, help="Message schemas.")
calibrate_app = typer.Typer(no_args_is_help=True, help="Calibration: linear per-axis, camera intrinsics, hand-eye.")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks: measured figures, each against a baseline from the same run.")
deploy_app = typer.Typer(no_args_is_help=True, help="Deploy files: router configs with mutual TLS and access control.")
app.add_typer(schemas_app, name="schemas")
app.add_typer(deploy_app, name="deploy")
app.add_typer(calibrate_app, name="calibrate")
app.add_typer(bench_app, name="bench")

ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="Cell config (TOML).")]
ConnectOpt = Annotated[list[str] | None, typer.Option("--connect", "-e", help="Zenoh endpoint (repeatable).")]
# Mutual TLS for agents (docs/deploy.md): pass both to schemas.tls.bus_config / open_bus.
TlsDirOpt = Annotated[Path | None, typer.Option(
    "--tls", envvar="PICKCELL_TLS_DIR",
    help="Certificate dir from deploy/make-certs.sh: uses DIR/ca.pem, DIR/NAME.pem, DIR/NAME.key.")]
IdentityOpt = Annotated[str | None, typer.Option(
    "--identity", envvar="PICKCELL_IDENTITY", help="Identity NAME in the --tls dir: vision, robot, amr, monitor.")]


@app.callback()
def _root(verbose: Annotated[int, typer.Option("--verbose", "-v", count=True, help="More logs (stderr).")] = 0,
          quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Only errors.")] = False) -> None:
    level = logging.ERROR if quiet else (logging.WARNING, logging.INFO, logging.DEBUG)[min(verbose + 1, 2)]
    logging.basicConfig(level=level, stream=sys.stderr, force=True,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


# ----------------------------------------------------------------------------- schemas


@schemas_app.command("export")
def schemas_export(directory: Annotated[Path, typer.Argument(help="Where to write *.schema.json.")]) -> None:
    """Write the JSON Schema of every message, for consumers in other languages."""
    from schemas.export import export_schemas

    for path in export_schemas(directory):
        typer.echo(str(path))


@app.command("check-config")
def check_config(config: Annotated[Path, typer.Argument(help="Cell config (TOML) to validate.")]) -> None:
    """Validate a cell config; print the resolved config as JSON on stdout."""
    from schemas.config import load_config

    typer.echo(load_config(config).model_dump_json())


# ----------------------------------------------------------------------------- vision


@app.command()
def detect(
    images: Annotated[list[Path], typer.Argument(help="Image files.")],
    config: ConfigOpt = None,
    json_out: Annotated[bool, typer.Option("--json", help="One DetectionFrame JSON line per image.")] = False,
    annotate: Annotated[Path | None, typer.Option("--annotate", help="Write annotated images here.")] = None,
) -> None:
    """Detect the configured objects in image files."""
    from agent.vision.detect_cmd import run_detect

    raise typer.Exit(run_detect(images, config, json_out=json_out, annotate_dir=annotate))


@app.command()
def vision(
    config: ConfigOpt = None,
    source: Annotated[str | None, typer.Option(help="synthetic | device:N | file:PATH | stream:URL | folder:PATH")] = None,
    connect: ConnectOpt = None,
    preview_dir: Annotated[Path | None, typer.Option("--preview-dir", help="Save annotated previews here.")] = None,
    max_frames: Annotated[int | None, typer.Option(help="Stop after this many frames.")] = None,
    tls: TlsDirOpt = None,
    identity: IdentityOpt = None,
) -> None:
    """Run the vision agent: publish DetectionFrames on pickcell/{cell_id}/vision/detections."""
    from agent.vision.node import run_vision

    run_vision(config, source=source, connect=connect or [], preview_dir=preview_dir, max_frames=max_frames,
               tls_dir=tls, identity=identity)
    _exit_after_clean_stop(0)


def _exit_after_clean_stop(code: int) -> None:
    """End the process without the interpreter's finalization, once an agent has stopped cleanly
    (its threads joined, its session closed). At finalization CPython ends a thread that still
    wants the GIL with pthread_exit; inside a native library's catch-all (a Zenoh callback, an
    OpenCV call) that forced unwind aborts the process ("FATAL: exception not rethrown", SIGABRT):
    seen on the vision agent's SIGTERM under load. Nothing is left to flush but the standard streams."""
    import logging
    import os

    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)


@app.command()
def grab(
    out: Annotated[Path, typer.Option("--out", help="Folder for the PNG files.")],
    config: ConfigOpt = None,
    source: Annotated[str | None, typer.Option(help="synthetic | device:N | file:PATH | stream:URL | folder:PATH")] = None,
    count: Annotated[int, typer.Option(help="Frames to save.")] = 1,
) -> None:
    """Save frames from a source as PNG files (e.g. checkerboard views for calibrate camera)."""
    from agent.vision.grab import run_grab

    run_grab(config, source, out, count)


@app.command()
def router(
    listen: Annotated[list[str] | None, typer.Option("--listen", "-l", help="Endpoint to listen on (repeatable).")] = None,
    connect: ConnectOpt = None,
    zenoh_config: Annotated[Path | None, typer.Option(
        "--zenoh-config", help="A zenoh JSON5 config file (TLS, ACL), e.g. from `pickcell deploy router-config`; "
        "its endpoints are kept unless --listen/--connect are given.")] = None,
) -> None:
    """Run a Zenoh router until SIGINT/SIGTERM."""
    from agent.cell.router import run_router

    default_listen = [] if zenoh_config is not None else ["tcp/127.0.0.1:7447"]
    run_router(listen or default_listen, connect or [], zenoh_config)


@deploy_app.command("router-config")
def deploy_router_config(
    cell: Annotated[str, typer.Option("--cell", help="Cell id (as in [cell].id).")],
    certs: Annotated[Path, typer.Option("--certs", help="Certificate dir on the router host (make-certs.sh --out).")],
    listen: Annotated[list[str] | None, typer.Option("--listen", "-l", help="tls/ endpoint (repeatable).")] = None,
    connect: Annotated[list[str] | None, typer.Option(
        "--connect", "-e", help="tls/ endpoint of the plant router to join (repeatable).")] = None,
    plant: Annotated[str, typer.Option("--plant", help="Plant id: the plant router's CN is router.PLANT.")] = "plant",
) -> None:
    """Print a cell router's zenoh config (JSON5): mutual TLS, default-deny ACL per identity."""
    from agent.cell.router import cell_router_config, render_json5

    conf = cell_router_config(cell, certs, listen or ["tls/0.0.0.0:7447"], connect or [], plant)
    typer.echo(render_json5(conf, f"Cell router of {cell}: generated by `pickcell deploy router-config`.\n"
                            "Run it with `pickcell router --zenoh-config THIS_FILE`."), nl=False)


@deploy_app.command("plant-config")
def deploy_plant_config(
    cells: Annotated[list[str], typer.Option("--cell", help="Cell id whose router joins (repeatable).")],
    certs: Annotated[Path, typer.Option("--certs", help="Certificate dir on the plant router host.")],
    listen: Annotated[list[str] | None, typer.Option("--listen", "-l", help="tls/ endpoint (repeatable).")] = None,
    plant: Annotated[str, typer.Option("--plant", help="Plant id (the CN of this router is router.PLANT).")] = "plant",
) -> None:
    """Print the plant router's zenoh config (JSON5) that the cell routers join."""
    from agent.cell.router import plant_router_config, render_json5

    conf = plant_router_config(cells, certs, listen or ["tls/0.0.0.0:7447"], plant)
    typer.echo(render_json5(conf, f"Plant router {plant} for cells {', '.join(cells)}: generated by "
                            "`pickcell deploy plant-config`.\nRun it with `pickcell router --zenoh-config THIS_FILE`."),
               nl=False)


@app.command()
def synth(
    out: Annotated[Path, typer.Option("--out", "-o", help="An image file (one scene) or a directory (dataset).")],
    config: ConfigOpt = None,
    count: Annotated[int, typer.Option(help="Scenes; > 1 writes a dataset (images + truth.csv).")] = 1,
    seed: Annotated[int | None, typer.Option(help="Random seed (default: synthetic.seed).")] = None,
    objects: Annotated[int | None, typer.Option(help="Objects per random scene.")] = None,
) -> None:
    """Render synthetic camera images (and their ground truth) from the config."""
    from agent.vision.synth_cmd import run_synth

    for path in run_synth(config, out, count=count, seed=seed, objects=objects):
        typer.echo(str(path))


@app.command("eval")
def eval_cmd(
    config: ConfigOpt = None,
    dataset: Annotated[Path | None, typer.Option(help="Folder of images + truth.csv.")] = None,
    synthetic: Annotated[int | None, typer.Option(help="Evaluate on N synthetic scenes.")] = None,
    mode: Annotated[str, typer.Option(help="camera | workspace (synthetic only).")] = "camera",
    seed: Annotated[int, typer.Option(help="Random seed of the synthetic scenes.")] = 1,
    json_out: Annotated[bool, typer.Option("--json", help="Print the tables as one JSON line.")] = False,
) -> None:
    """Accuracy tables of the seeds (000 Table 1, 001 Table 2)."""
    from agent.vision.evaluate import run_eval

    raise typer.Exit(run_eval(config, dataset=dataset, synthetic=synthetic, mode=mode, seed=seed, json_out=json_out))


@calibrate_app.command("linear")
def calibrate_linear(
    csv: Annotated[Path, typer.Argument(help="CSV with columns true,measured.")],
    axis: Annotated[str, typer.Option(help="x | y | z")],
    config: ConfigOpt = None,
    plot: Annotated[Path | None, typer.Option(help="Where to save the plot (default: next to the CSV).")] = None,
) -> None:
    """Fit seed equation (2), x = (y − d)/k, and write k and d into the config."""
    from agent.vision.calibration import run_calibrate_linear

    run_calibrate_linear(csv, axis, config, plot)


@calibrate_app.command("camera")
def calibrate_camera(
    images: Annotated[list[Path], typer.Argument(help="Checkerboard images.")],
    board: Annotated[str, typer.Option(help="Inner corners, COLSxROWS, e.g. 9x6.")],
    square_m: Annotated[float, typer.Option("--square-m", help="Square side in metres.")],
    config: ConfigOpt = None,
) -> None:
    """Calibrate the intrinsics from checkerboard images; write fx, fy, cx, cy, dist."""
    from agent.vision.calibration import run_calibrate_camera

    run_calibrate_camera(images, board, square_m, config)


@bench_app.command("node")
def bench_node(
    config: ConfigOpt = None,
    duration_s: Annotated[float, typer.Option("--duration-s", help="Seconds of frames counted.")] = 5.0,
    queries: Annotated[int, typer.Option(help="`latest` queries timed.")] = 200,
    json_out: Annotated[bool, typer.Option("--json", help="One JSON line.")] = False,
) -> None:
    """`pickcell vision --source synthetic` through a router: frames/s and latest-query latency."""
    from agent.cell.bench_node import run_bench_node

    run_bench_node(config, duration_s=duration_s, queries=queries, json_out=json_out)


@bench_app.command("vision")
def bench_vision(
    frames: Annotated[int, typer.Option(help="Frames per resolution.")] = 300,
    config: ConfigOpt = None,
    files: Annotated[int, typer.Option(help="1280x720 files for the process-to-process run.")] = 300,
) -> None:
    """Per-frame latency at 640x480 and 1280x720 against the bare seed pipeline."""
    from agent.vision.bench import run_bench_vision

    run_bench_vision(frames, config, files=files)


@bench_app.command("e2e")
def bench_e2e(
    config: ConfigOpt = None,
    frames: Annotated[int, typer.Option(help="Frames for the capture-to-robot latency.")] = 300,
    duration_s: Annotated[float, typer.Option("--duration-s", help="Seconds per router-load run.")] = 5.0,
    cells: Annotated[str, typer.Option(help="Comma-separated K values for the router load.")] = "1,4,16",
    json_out: Annotated[bool, typer.Option("--json", help="One JSON line.")] = False,
) -> None:
    """Frame capture -> detection at a router client (p50, p99) and router load with K cells at 30 Hz."""
    from agent.cell.bench_e2e import run_bench_e2e

    run_bench_e2e(config, frames=frames, duration_s=duration_s,
                  cells=tuple(int(c) for c in cells.split(",") if c.strip()), json_out=json_out)


@app.command()
def deliver(
    delivery_id: Annotated[str, typer.Argument(help="The delivery's id (idempotent: repeats never pick twice).")],
    config: ConfigOpt = None,
    label: Annotated[str | None, typer.Option(help="Expected object name.")] = None,
    connect: ConnectOpt = None,
    wait: Annotated[bool, typer.Option(help="Wait for the job's end; exit 0 only if loaded.")] = False,
    timeout_s: Annotated[float, typer.Option("--timeout-s", help="Seconds to wait for the ack (and the end).")] = 60.0,
    tls: TlsDirOpt = None,
    identity: IdentityOpt = None,
) -> None:
    """The AMR bridge: announce a delivery on pickcell/{cell_id}/amr/delivery until the robot agent acknowledges it."""
    from agent.cell.amr import run_deliver

    raise typer.Exit(run_deliver(config, delivery_id, label=label, connect=connect or [], wait=wait,
                                 timeout_s=timeout_s, tls_dir=tls, identity=identity))


@app.command("amr-bridge")
def amr_bridge(
    config: ConfigOpt = None,
    connect: ConnectOpt = None,
    tls: TlsDirOpt = None,
    identity: IdentityOpt = None,
) -> None:
    """VDA 5050 AMR bridge ([amr] table): a vehicle's FINISHED drop at the station -> acknowledged delivery;
    the station's readiness, retained, on {interface}/{version}/pickcell/{cell_id}/station."""
    from agent.vda5050.bridge import run_amr_bridge

    raise typer.Exit(run_amr_bridge(config, connect=connect or [], tls_dir=tls, identity=identity))


@app.command("clear-attention")
def clear_attention(
    config: ConfigOpt = None,
    connect: ConnectOpt = None,
    note: Annotated[str | None, typer.Option(help="What the operator did (logged by the agent).")] = None,
    timeout_s: Annotated[float, typer.Option("--timeout-s", help="Seconds to wait for the robot agent.")] = 5.0,
    tls: TlsDirOpt = None,
    identity: IdentityOpt = None,
) -> None:
    """Tell the robot agent the arm is clear after it found no safe retreat (RobotState attention)."""
    from agent.cell.attention import run_clear_attention

    raise typer.Exit(run_clear_attention(config, connect=connect or [], note=note, timeout_s=timeout_s, tls_dir=tls,
                                         identity=identity))


@app.command()
def sim(
    config: ConfigOpt = None,
    deliveries: Annotated[int, typer.Option(help="Deliveries per cell.")] = 3,
    seed: Annotated[int, typer.Option(help="Seed of the delivery poses (reproducible runs).")] = 0,
    cells: Annotated[int, typer.Option(help="Cells, each with its own mock on 127.0.0.x, agents and cell id.")] = 1,
    connect: ConnectOpt = None,
    json_out: Annotated[bool, typer.Option("--json", help="Last stdout line: the run's summary as JSON.")] = False,
    calibrate: Annotated[bool, typer.Option(help="Run the hand-eye calibration in the simulation first.")] = False,
    workdir: Annotated[Path | None, typer.Option(help="Keep configs, logs and journals here.")] = None,
    base_host: Annotated[str, typer.Option(help="Loopback address of the first cell's mock.")] = "127.0.0.1",
    preview_dir: Annotated[Path | None, typer.Option(help="Save the annotated preview stream here.")] = None,
    amr: Annotated[str | None, typer.Option(
        "--amr", help="vda5050: a simulated VDA 5050 vehicle delivers, through `pickcell amr-bridge` over MQTT.")] = None,
    mqtt: Annotated[str | None, typer.Option(
        "--mqtt", help="With --amr: the broker, mqtt://HOST:PORT (default: start Mosquitto on a free loopback port).")] = None,
    record: Annotated[Path | None, typer.Option(
        "--record", help="Record every cell to DIR/<cell_id>.mcap (and snapshot its failed jobs).")] = None,
    operator: Annotated[str | None, typer.Option(
        help="Run the operator view beside the cell on HOST:PORT (its URL is printed first).")] = None,
    linger_s: Annotated[float, typer.Option(
        "--linger-s", help="Keep the cell (and the view) up this many seconds after the last delivery.")] = 0.0,
) -> None:
    """Run the whole simulated cell: router, mock UR, vision and robot agents, mobile-robot deliveries."""
    from agent.cell.sim import run_sim

    raise typer.Exit(run_sim(config, deliveries=deliveries, seed=seed, cells=cells, connect=connect or [],
                             json_out=json_out, calibrate=calibrate, workdir=workdir, base_host=base_host,
                             preview_dir=preview_dir, amr=amr, mqtt=mqtt, record_dir=record, operator=operator,
                             linger_s=linger_s))


@app.command()
def soak(
    deliveries: Annotated[int, typer.Option(help="Deliveries per cell.")] = 20,
    seed: Annotated[int, typer.Option(help="Seed of the fault schedule and the delivery poses.")] = 0,
    cells: Annotated[int, typer.Option(help="Cells, each with its own mock on 127.0.0.x, agents and cell id.")] = 1,
    json_out: Annotated[bool, typer.Option("--json", help="Last stdout line: the run's summary as JSON.")] = False,
    config: ConfigOpt = None,
    workdir: Annotated[Path | None, typer.Option(help="Keep configs, logs and journals here.")] = None,
    base_host: Annotated[str, typer.Option(help="Loopback address of the first cell's mock.")] = "127.0.0.1",
    fault_rate: Annotated[float, typer.Option(
        "--fault-rate", help="Share of the deliveries hit by a fault (at least one per kind while <= 55 %).")] = 0.25,
    faults: Annotated[str | None, typer.Option(
        help="Comma-separated fault kinds to draw from (default: all of them).")] = None,
) -> None:
    """Seeded chaos soak: the simulated cell under a schedule of faults; exit 0 only when the run holds."""
    from agent.cell.soak import run_soak

    kinds = tuple(k.strip() for k in faults.split(",") if k.strip()) if faults is not None else None
    raise typer.Exit(run_soak(config, deliveries=deliveries, seed=seed, cells=cells, json_out=json_out,
                              workdir=workdir, base_host=base_host, fault_rate=fault_rate, kinds=kinds))


# ----------------------------------------------------------------------------- record, replay, ROS 2


@app.command()
def record(
    config: ConfigOpt = None,
    connect: ConnectOpt = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="The MCAP file to write.")] = None,
    duration_s: Annotated[float | None, typer.Option("--duration-s", help="Stop after S seconds.")] = None,
    key: Annotated[list[str] | None, typer.Option("--key", help="Key expression to record (repeatable); "
                                                   "default pickcell/{cell_id}/**.")] = None,
    snapshot_s: Annotated[float | None, typer.Option(
        "--snapshot-s", help="Keep the last S s and write <journal dir>/jobs/job-<id>.mcap per failed or rejected job.")] = None,
    tls: TlsDirOpt = None,
    identity: IdentityOpt = None,
) -> None:
    """Record the cell's traffic into MCAP (Foxglove opens it), and/or snapshot every failed job."""
    from agent.record.recorder import run_record

    raise typer.Exit(run_record(config, connect=connect or [], out=out, duration_s=duration_s, key_exprs=key or [],
                                snapshot_s=snapshot_s, tls_dir=tls, identity=identity))


@app.command()
def replay(
    recording: Annotated[Path, typer.Argument(help="An MCAP file from `pickcell record`.")],
    connect: ConnectOpt = None,
    rate: Annotated[float, typer.Option(help="Speed factor: the recorded spacing divided by R.")] = 1.0,
    cell_id: Annotated[str | None, typer.Option("--cell-id", help="Publish as this cell (keys and payloads).")] = None,
    key: Annotated[list[str] | None, typer.Option("--key", help="Only these key expressions (repeatable).")] = None,
    loop: Annotated[bool, typer.Option("--loop", help="Start over when the file ends.")] = False,
    explain: Annotated[bool, typer.Option("--explain", help="Offline: what the robot agent decides on the "
                                          "recorded deliveries and frames, and why.")] = False,
    config: ConfigOpt = None,
    tls: TlsDirOpt = None,
    identity: IdentityOpt = None,
) -> None:
    """Re-publish a recording with its recorded spacing (stamps renewed), or explain its decisions."""
    from agent.record.replay import run_replay

    raise typer.Exit(run_replay(recording, connect=connect or [], rate=rate, cell_id=cell_id, key_exprs=key or [],
                                loop=loop, explain=explain, config_path=config, tls_dir=tls, identity=identity))


@app.command("ros2")
def ros2_cmd(
    config: ConfigOpt = None,
    connect: ConnectOpt = None,
    domain_id: Annotated[int, typer.Option("--domain-id", help="ROS_DOMAIN_ID of the ROS 2 side.")] = 0,
    tls: TlsDirOpt = None,
    identity: IdentityOpt = None,
) -> None:
    """Publish the cell into ROS 2 (rmw_zenoh format): /tf_static, /tf, /joint_states, detections, preview."""
    from agent.ros2.bridge import run_ros2

    raise typer.Exit(run_ros2(config, connect=connect or [], domain_id=domain_id, tls_dir=tls, identity=identity))
# ----------------------------------------------------------------------------- operator view


@app.command()
def operator(
    config: ConfigOpt = None,
    connect: ConnectOpt = None,
    listen: Annotated[str, typer.Option(help="HOST:PORT to serve on (loopback by default).")] = "127.0.0.1:8080",
    token_file: Annotated[Path | None, typer.Option(
        "--token-file", help="File holding the bearer token of the actions (default: one generated, printed once).")] = None,
    tls: TlsDirOpt = None,
    identity: IdentityOpt = None,
    certfile: Annotated[Path | None, typer.Option(help="HTTPS: the server's certificate (PEM).")] = None,
    keyfile: Annotated[Path | None, typer.Option(help="HTTPS: the certificate's key (PEM).")] = None,
) -> None:
    """The operator view: a web page with the live preview, jobs and their pictures, robot state, alarms, actions."""
    from agent.operator.server import run_operator

    run_operator(config, connect=connect or [], listen=listen, token_file=token_file, tls_dir=tls, identity=identity,
                 certfile=certfile, keyfile=keyfile)


# ----------------------------------------------------------------------------- robot


@app.command("mock-ur")
def mock_ur(
    host: Annotated[str, typer.Option(help="Address to serve on (127.0.0.x).")] = "127.0.0.1",
    config: ConfigOpt = None,
    faults: Annotated[str | None, typer.Option(help="Faults, ';'-separated name[:key=value,...], e.g. 'pstop_next_move;slow_moves:factor=3'.")] = None,
    control_port: Annotated[int, typer.Option(help="Port of the mock's own control API (world, faults).")] = 30100,
) -> None:
    """Serve a mock UR e-Series controller (dashboard, script ports, RTDE) until SIGINT/SIGTERM."""
    from robot.mock_ur.server import run_mock_ur

    run_mock_ur(host, config, faults, control_port)


# ----------------------------------------------------------------------------- robot agent


@app.command("robot")
def robot_cmd(
    config: ConfigOpt = None,
    connect: ConnectOpt = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Log each target and check; move nothing.")] = False,
    journal: Annotated[Path | None, typer.Option(help="Job journal (SQLite); default: the config's pick.journal_path.")] = None,
    tls: TlsDirOpt = None,
    identity: IdentityOpt = None,
) -> None:
    """Run the robot agent: DeliveryEvent -> pick -> load the mill; JobStatus on pickcell/{cell_id}/jobs/*."""
    from robot.node import run_robot

    run_robot(config, connect or [], dry_run=dry_run, journal_path=str(journal) if journal else None,
              tls_dir=tls, identity=identity)


def _calibrate_handeye(
    config: Annotated[Path, typer.Option("--config", "-c", help="Cell config (TOML); the result is written here.")],
    connect: ConnectOpt = None,
    poses: Annotated[int, typer.Option(help="Poses in the fit.")] = 12,
    holdout: Annotated[int, typer.Option(help="Extra poses kept out of the fit, as the check.")] = 2,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="List the poses; move nothing.")] = False,
) -> None:
    """Eye-to-hand calibration: move the held target through a grid, solve T_base_camera, gate, write back."""
    from robot.handeye import run_calibrate_handeye

    raise typer.Exit(run_calibrate_handeye(config, connect or [], poses=poses, holdout=holdout, dry_run=dry_run))


calibrate_app.command("handeye")(_calibrate_handeye)
calibrate_app.command("hand-eye", hidden=True)(_calibrate_handeye)


@bench_app.command("record")
def bench_record(
    config: ConfigOpt = None,
    duration_s: Annotated[float, typer.Option("--duration-s", help="Seconds measured per repetition.")] = 20.0,
    repeats: Annotated[int, typer.Option(help="Repetitions.")] = 2,
    json_out: Annotated[bool, typer.Option("--json", help="Print the figures as one JSON line.")] = False,
) -> None:
    """`pickcell record` at 30 Hz detections, 10 Hz state, 2 Hz previews: CPU % of one core and MB/h, vs a receive-only baseline."""
    from agent.record.bench import run_bench_record

    raise typer.Exit(run_bench_record(config, duration_s=duration_s, repeats=repeats, json_out=json_out))


@bench_app.command("robot")
def bench_robot(
    deliveries: Annotated[int, typer.Option(help="Deliveries (one full job each).")] = 30,
    config: ConfigOpt = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the figures as one JSON line.")] = False,
) -> None:
    """Delivery event -> first motion command (p50/p99), with a settled detection at hand; zenoh baseline."""
    from robot.bench import run_bench_robot

    raise typer.Exit(run_bench_robot(deliveries, config, json_out=json_out))


@bench_app.command("operator")
def bench_operator(
    config: ConfigOpt = None,
    duration_s: Annotated[float, typer.Option("--duration-s", help="Seconds per phase (idle, traffic, page).")] = 10.0,
    rounds: Annotated[int, typer.Option(help="Rounds of the three phases.")] = 2,
    json_out: Annotated[bool, typer.Option("--json", help="Print the figures as one JSON line.")] = False,
    browser: Annotated[bool, typer.Option(help="Also JobStatus -> page DOM in headless Chromium (dev extra).")] = False,
) -> None:
    """The operator view's CPU with 30 Hz detections and 2 Hz previews (vs idle), and JobStatus -> SSE latency."""
    from agent.operator.bench import run_bench_operator

    raise typer.Exit(run_bench_operator(config, duration_s=duration_s, rounds=rounds, json_out=json_out,
                                        browser=browser))


@bench_app.command("mock-ur")
def bench_mock_ur(
    duration_s: Annotated[float, typer.Option("--duration-s", help="Measurement time.")] = 10.0,
    host: Annotated[str, typer.Option(help="Loopback address for the benchmark's mock.")] = "127.0.0.250",
    clients: Annotated[int, typer.Option(help="RTDE clients, each in its own process.")] = 3,
    rate_hz: Annotated[float, typer.Option("--rate-hz", help="Requested stream frequency.")] = 500.0,
    json_out: Annotated[bool, typer.Option("--json", help="Print the figures as one JSON line.")] = False,
) -> None:
    """Mock UR RTDE stream to N clients: inter-arrival jitter p99 and the mock's CPU, vs an idle sleep loop."""
    from robot.mock_ur.bench import run_bench_mock_ur

    raise typer.Exit(run_bench_mock_ur(duration_s, host, clients, rate_hz, json_out=json_out))


# ----------------------------------------------------------------------------- train (learned detector)

train_app = typer.Typer(no_args_is_help=True, help="Train models (needs the [train] extra: torch, onnx).")
app.add_typer(train_app, name="train")


@train_app.command("detector")
def train_detector(
    out: Annotated[Path, typer.Option("--out", "-o", help="The ONNX file to write (the model card goes beside it).")],
    config: ConfigOpt = None,
    images: Annotated[int, typer.Option(help="Rendered training scenes.")] = 1200,
    epochs: Annotated[int, typer.Option(help="Passes over them.")] = 12,
    seed: Annotated[int, typer.Option(help="Seed of the scenes, the augmentation and the weights.")] = 0,
    eval_images: Annotated[int, typer.Option("--eval-images", help="Held-out scenes for the model card.")] = 60,
    cache: Annotated[Path | None, typer.Option(help="Keep the rendered scenes here; a later run reads them back.")] = None,
    budget_min: Annotated[float | None, typer.Option("--budget-min", help="Stop training after this many minutes "
                                                     "(the learning rate schedule follows the time).")] = None,
) -> None:
    """Render scenes, train the rotated-box detector, export ONNX, evaluate held out, write the model card."""
    from agent.vision.train_cmd import run_train_detector

    run_train_detector(config, out, images=images, epochs=epochs, seed=seed, eval_images=eval_images, cache=cache,
                       budget_min=budget_min)


@train_app.command("ends")
def train_ends(
    out: Annotated[Path, typer.Option("--out", "-o", help="The ONNX file to write (its card <out>.md beside it).")],
    config: ConfigOpt = None,
    images: Annotated[int, typer.Option(help="Rendered training scenes.")] = 2400,
    epochs: Annotated[int, typer.Option(help="Passes over their crops.")] = 15,
    seed: Annotated[int, typer.Option(help="Seed of the scenes, the perturbations and the weights.")] = 0,
    eval_images: Annotated[int, typer.Option("--eval-images", help="Held-out scenes for the model card.")] = 300,
) -> None:
    """Render scenes, train the end check of the learned detector, export ONNX, evaluate held out, write its card."""
    from agent.vision.ends_cmd import run_train_ends

    run_train_ends(config, out, images=images, epochs=epochs, seed=seed, eval_images=eval_images)


def main() -> None:
    """Console entry point: user errors become one line on stderr and exit code 2."""
    try:
        app()  # standalone: typer/click handle usage errors (exit 2) and ^C themselves
    except PickcellError as e:
        print(f"pickcell: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
