"""``capsviz inspect PATH [PATH ...]``: read recorded episodes back and report on them.

PATHs are ``.rrd`` files or run directories. ``--summary`` prints the report (gate, System 2, drift events,
worst episodes first), ``--json FILE`` writes it as JSON, ``--plots DIR`` writes PNG plots. Two ``.rrd``
files mean compare mode: where their executed actions first diverge, and the decision on each side.
Without any of those flags the recordings are served in the browser (capsviz's review view, or Rerun's
web viewer with ``--rerun``) until Ctrl-C.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from capsviz.commands._options import add_server_options, path_arg

PROG = "capsviz inspect"
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
DEFAULT_WEB_PORT = 9090
DEFAULT_GRPC_PORT = 9876


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``inspect``; cheap (no rerun, torch or mujoco import)."""
    parser = subparsers.add_parser(
        "inspect",
        help="report on recorded episodes (.rrd files or run directories): summary, drift events, plots, compare",
        description="Read capsviz recordings back and report on them. Two .rrd files: compare them (first step "
        "where the executed actions diverge). Without --summary/--json/--plots, serve them in the browser.",
    )
    parser.add_argument("paths", nargs="+", type=path_arg, metavar="PATH", help=".rrd file or run directory (episode_*.rrd)")
    parser.add_argument("--summary", action="store_true", help="print the report: per-episode table, drift events, worst first")
    parser.add_argument("--json", type=path_arg, default=None, metavar="FILE", help="write the report as JSON ('-' for stdout)")
    parser.add_argument("--plots", type=path_arg, default=None, metavar="DIR", help="write PNG plots (entropy/gate/drift per episode, trigger-rate histogram)")
    parser.add_argument("--worst", type=int, default=5, metavar="N", help="worst episodes detailed in --summary (default 5)")
    parser.add_argument("--explain", action="store_true",
                        help="first run capsviz explain on every failed episode that has no explanation yet, writing "
                             "explain_<episode>.json/.png/.rrd beside it; the report (--summary by default) then shows "
                             "each one's pivotal window")  # fmt: skip
    parser.add_argument("--merge-out", type=path_arg, default=None, metavar="FILE",
                        help="with two .rrd files: write one recording holding both, under /a and /b, with a side-by-side "
                             "blueprint (a world view each, their entropy and gate overlaid on one timeline)")  # fmt: skip
    parser.add_argument("--samples", type=int, default=32, metavar="S", help="explain's branches per chunk with --explain (default 32)")
    parser.add_argument("--explanations", type=path_arg, default=None, metavar="DIR",
                        help="read the episodes' explanations from DIR (what capsviz explain REC --out DIR wrote; matched "
                             "by recording id) before looking beside each recording; with --explain, write them there")  # fmt: skip
    rerun = parser.add_mutually_exclusive_group()
    rerun.add_argument("--rerun", action="store_true", help="serve the recordings in Rerun's web viewer instead")
    rerun.add_argument("--serve", action="store_true",
                       help="serve run directories through Rerun's catalog server on --grpc-port (a dataset per directory, "
                            "a segment per episode, its properties as columns); print deep links to each episode's drift "
                            "and pivotal events (also in --json FILE) and flag incomplete files; until Ctrl-C")  # fmt: skip
    rerun.add_argument("--connect", nargs="?", const="rerun+http://127.0.0.1:9876/proxy", default=None, metavar="URL",
                       help="send the recordings to a Rerun viewer you already run (default URL "
                            "rerun+http://127.0.0.1:9876/proxy), then exit")  # fmt: skip
    add_server_options(parser, viser_port=DEFAULT_PORT, web_port=DEFAULT_WEB_PORT, grpc_port=DEFAULT_GRPC_PORT,
                       web_help="Rerun web viewer port with --rerun", grpc_help="Rerun gRPC server port with --rerun")  # fmt: skip
    parser.add_argument("--port", type=int, default=None, metavar="PORT",
                        help="deprecated: --viser-port, or --web-port with --rerun")  # fmt: skip
    parser.set_defaults(run=run)
    return parser


def fail(message: str) -> int:
    """Print one ``capsviz inspect: error: ...`` line and return exit code 2."""
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    from capsviz.trace.rrd import RecordingError, recover_run

    if args.worst < 0:
        return fail(f"--worst must be >= 0, got {args.worst}")
    from capsviz.commands.explain import MAX_SAMPLES

    if args.explain and not 1 <= args.samples <= MAX_SAMPLES:
        return fail(f"--samples must be in 1..{MAX_SAMPLES:,}, got {args.samples}")
    from capsviz.commands._options import OptionError, check_host, check_output_dir, check_output_file

    try:
        args.host = check_host(args.host)
        if args.json is not None and str(args.json) != "-" and not args.serve:
            check_output_file(args.json, "--json")
        if args.plots is not None:
            check_output_dir(args.plots, "--plots")
    except OptionError as exc:
        return fail(str(exc))
    if args.merge_out is not None:
        return _merge(args)
    if args.serve:
        return _serve_catalog(args)
    explanations = None
    if args.explanations is not None:
        if args.explanations.exists() and not args.explanations.is_dir():
            return fail(f"--explanations {args.explanations}: not a directory; pass the directory given to capsviz explain --out")
        if not args.explain:
            from capsviz.inspect.sidecar import explanation_index

            try:
                explanations = explanation_index(args.explanations)
            except ValueError as exc:
                return fail(str(exc))
    if args.port is not None:  # the old name of the one port each view serves its page on
        args.web_port, args.viser_port = (args.port, args.viser_port) if args.rerun else (args.web_port, args.port)
    from capsviz.commands._options import check_port_number

    try:
        for flag, port in (("--viser-port", args.viser_port), ("--web-port", args.web_port), ("--grpc-port", args.grpc_port)):
            check_port_number(port, "--port" if args.port is not None and port == args.port else flag)
    except OptionError as exc:
        return fail(str(exc))
    try:
        # A run directory's unreadable file is left out with a warning; journals left by a kill are read.
        traces, problems = recover_run(args.paths)
        files = [Path(t.source) for t in traces if t.source.endswith(".rrd")]  # what --rerun serves
    except RecordingError as exc:
        return fail(str(exc))
    if explanations is not None and not any(t.recording_id in explanations for t in traces):
        return fail(f"--explanations {args.explanations}: none of its {len(explanations)} explanation(s) is of these "
                    "recordings (matched by recording id); pass the directory explain --out wrote for them")  # fmt: skip
    for warning in [*problems, *(w for trace in traces for w in trace.warnings)]:
        print(f"{PROG}: warning: {warning}", file=sys.stderr)
    divergence = None
    if len(args.paths) == 2 and all(p.is_file() for p in args.paths) and len(traces) == 2:  # one file named twice: no compare
        from capsviz.inspect import compare

        try:
            divergence = compare(traces[0], traces[1])
        except ValueError as exc:
            return fail(str(exc))
        # With `--json -` stdout carries the JSON document alone; the text goes to stderr.
        print(divergence.describe(), file=sys.stderr if str(args.json) == "-" else sys.stdout)
    if args.connect is not None:
        from capsviz.commands._options import OptionError, check_viewer_url

        try:
            check_viewer_url(args.connect)
        except OptionError as exc:
            return fail(str(exc))
        try:
            _send_recordings(files, args.connect)
        except Exception as exc:  # rerun raises its own types for an unreachable or bad URL
            return fail(f"could not send the recordings to {args.connect}: {' '.join(str(exc).split())}")
        print(f"sent {len(files)} recording(s) to {args.connect}", file=sys.stderr)
        return 0
    if args.explain:
        code = _explain(traces, args)
        if code:
            return code
        if args.explanations is not None and any(args.explanations.glob("explain_*.json")):  # none: nothing failed
            from capsviz.inspect.sidecar import explanation_index

            try:
                explanations = explanation_index(args.explanations)
            except ValueError as exc:
                return fail(str(exc))
        args.summary = args.summary or (args.json is None and args.plots is None)
    args.explanation_index = explanations
    if args.rerun:
        return serve_rerun(files, args.host, args.web_port, args.grpc_port)
    if not (args.summary or args.json is not None or args.plots is not None):
        return _serve_review(traces, args, divergence)
    return _report(traces, args, divergence)


def _serve_catalog(args: argparse.Namespace) -> int:
    """``--serve``: the run directories through Rerun's catalog server (``capsviz.apps.catalog``), until a signal."""
    import json
    import signal

    from capsviz.commands._options import OptionError, check_output_file, check_port

    if bad := [p for p in args.paths if not p.is_dir()]:
        return fail(f"--serve serves run directories; {bad[0]} is not a directory")
    try:
        check_port(args.host, args.grpc_port, "--grpc-port")
        if args.json is not None and str(args.json) != "-":
            check_output_file(args.json, "--json")
    except OptionError as exc:
        return fail(str(exc))
    from capsviz.apps.catalog import format_catalog, serve_catalog
    from capsviz.trace.rrd import RecordingError

    try:
        catalog = serve_catalog(args.paths, host=args.host, port=args.grpc_port)
    except RecordingError as exc:
        return fail(str(exc))
    try:
        print(format_catalog(catalog), file=sys.stderr if str(args.json) == "-" else sys.stdout, flush=True)
        if args.json is not None:
            text = json.dumps(catalog.to_dict(), indent=2, default=str)
            if str(args.json) == "-":
                print(text, flush=True)
            else:
                tmp = args.json.with_name(f".{args.json.name}.tmp")
                tmp.write_text(text + "\n")
                tmp.replace(args.json)
        signals = {signal.SIGINT, signal.SIGTERM}
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, signals)  # taken by sigwait, not as an exception mid-print
        try:
            print(f"serving until Ctrl-C: {catalog.url}", file=sys.stderr, flush=True)
            signal.sigwait(signals)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)
    finally:
        catalog.close()
    return 0


def _merge(args: argparse.Namespace) -> int:
    """``--merge-out``: both recordings in one file (``capsviz.sinks.merge``); checked before anything is read."""
    from capsviz.commands._options import OptionError, check_output_file

    if len(args.paths) != 2 or not all(p.suffix == ".rrd" and not p.is_dir() for p in args.paths):
        return fail(f"--merge-out needs exactly two .rrd files (one episode each), got {' '.join(map(str, args.paths))}")
    if missing := [p for p in args.paths if not p.is_file()]:
        return fail(f"--merge-out: {missing[0]} does not exist")
    out = args.merge_out
    if out.exists() or out.is_symlink():
        return fail(f"--merge-out {out} exists; give a new file name (it is never overwritten)")
    if out.suffix != ".rrd":
        return fail(f"--merge-out {out}: give a file name ending in .rrd")
    try:
        check_output_file(out, "--merge-out")
    except OptionError as exc:
        return fail(str(exc))
    from capsviz.sinks.merge import PREFIXES, merge_recordings
    from capsviz.trace.rrd import RecordingError

    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        sources = merge_recordings(args.paths[0], args.paths[1], out)
    except RecordingError as exc:
        return fail(str(exc))
    except OSError as exc:
        return fail(f"cannot write --merge-out {out}: {exc.strerror or exc}")
    except RuntimeError as exc:  # rerun's file sink: the file could not be made
        return fail(f"cannot write --merge-out {out}: {str(exc).splitlines()[0]}")
    a, b = (sources[p.strip("/")] for p in PREFIXES)
    print(f"{out}: {a['name']} under {PREFIXES[0]}, {b['name']} under {PREFIXES[1]}; open it with: rerun {out}")
    return 0


def _report(traces: list[Any], args: argparse.Namespace, divergence: Any) -> int:
    import json

    from capsviz.inspect import format_report, report_dict, summarize_run

    run_summary = summarize_run(traces, explanations=args.explanation_index)
    if args.summary:
        print(format_report(run_summary, worst=args.worst), file=sys.stderr if str(args.json) == "-" else sys.stdout)
    if args.json is not None:
        doc = report_dict(run_summary, divergence.to_dict() if divergence is not None else None)
        text = json.dumps(doc, indent=2, allow_nan=False)
        if str(args.json) == "-":
            print(text)
        else:
            try:
                args.json.parent.mkdir(parents=True, exist_ok=True)
                args.json.write_text(text + "\n")
            except OSError as exc:
                return fail(f"cannot write --json {args.json}: {exc.strerror or exc}")
            print(f"wrote {args.json}", file=sys.stderr)
    if args.plots is not None:
        if args.plots.exists() and not args.plots.is_dir():
            return fail(f"--plots {args.plots} exists and is not a directory")
        from capsviz.inspect.plots import write_plots

        written = write_plots(traces, run_summary.episodes, args.plots)
        print(f"wrote {len(written)} plot(s) to {args.plots}", file=sys.stderr)
    return 0


def _explain(traces: list[Any], args: argparse.Namespace) -> int:
    """``capsviz explain REC --samples S --out <REC's directory, or --explanations DIR>`` for every failed
    recorded episode without an explanation there (``capsviz.inspect.sidecar``); its table goes to stderr
    when stdout is --json."""
    import contextlib

    from capsviz.commands import explain
    from capsviz.inspect.sidecar import explanation_index, explanation_path

    have: set[str] = set()
    if args.explanations is not None and args.explanations.is_dir() and any(args.explanations.glob("explain_*.json")):
        try:
            have = set(explanation_index(args.explanations))
        except ValueError as exc:
            return fail(str(exc))
    where = lambda rec: args.explanations if args.explanations is not None else rec.parent  # noqa: E731
    todo = [Path(t.source) for t in traces if t.source.endswith(".rrd") and t.ended is not None and not t.ended.success
            and t.recording_id not in have
            and not (where(Path(t.source)) / explanation_path(t.source).name).exists()]  # fmt: skip
    out = sys.stderr if str(args.json) == "-" else sys.stdout
    for rec in todo:
        print(f"explaining {rec} (S = {args.samples}): capsviz explain {rec} --samples {args.samples} --out {where(rec)}",
              file=sys.stderr)  # fmt: skip
        with contextlib.redirect_stdout(out):
            code = explain.run(argparse.Namespace(target=rec, samples=args.samples, summary=False, json=False,
                                                  out=where(rec), all=False, policy=None, quiet=False))  # fmt: skip
        if code:
            return code
    return 0


def _serve_review(traces: list[Any], args: argparse.Namespace, divergence: Any) -> int:
    """The viser review view (``capsviz.apps.review``); blocks until Ctrl-C. With a ``divergence`` (two
    files) it shows the two recordings side by side."""
    from capsviz.apps.review import serve_traces
    from capsviz.inspect import find_drift_events
    from capsviz.sim import SceneError, load_mjcf

    for trace in traces:  # the view draws each recording's own scene: a deleted custom scene is one line, not a traceback
        try:
            load_mjcf(trace.started.scene)
        except SceneError as exc:
            return fail(f"{trace.source} was recorded in a scene that does not load now ({exc}); the review view "
                        "needs it (--summary, --json, --plots and --rerun do not)")  # fmt: skip
    from capsviz.inspect.sidecar import read_explanation

    drift, docs = [], []
    for t in traces:  # the pivotal window of an explained episode (--explanations, or beside it) is one of its events
        try:
            docs.append(read_explanation(t, index=args.explanation_index))
        except ValueError as exc:
            print(f"{PROG}: warning: {exc}", file=sys.stderr)
            docs.append(None)
        drift.append(find_drift_events(t, explanation=docs[-1]))
    serve_traces(traces, host=args.host, port=args.viser_port, drift=drift, compare=divergence, explanations=docs)
    return 0


def serve_rerun(files: list[Path], host: str, port: int, grpc_port: int) -> int:
    """Serve ``files`` in Rerun's web viewer until Ctrl-C and print the URL to open.

    The ``rerun`` CLI bundled with rerun-sdk hosts the viewer and a gRPC proxy bound to ``host``
    (``--serve-web --bind``); each recording's chunks, with capsviz's blueprint, are then sent into the
    proxy from here. (Given the files itself, rerun 0.41 keeps a core busy polling them.)
    """
    import os
    import signal
    import subprocess
    import time
    from urllib.parse import quote

    from capsviz.apps.rerun_web import listening as _listening, rerun_executable
    from capsviz.commands._options import OptionError, check_port

    try:
        for what, p in (("--web-port", port), ("--grpc-port", grpc_port)):
            check_port(host, p, what)
    except OptionError as exc:
        return fail(str(exc))
    exe = rerun_executable()
    if exe is None:
        return fail("the rerun executable was not found (is rerun-sdk installed in this environment?)")
    cmd = [exe, "--serve-web", "--bind", host, "--port", str(grpc_port), "--web-viewer-port", str(port), "--hide-welcome-screen"]
    env = os.environ | {"RUST_LOG": os.environ.get("RUST_LOG", "warn")}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        deadline = time.monotonic() + 20.0
        while not (_listening(host, port) and _listening(host, grpc_port)):
            if proc.poll() is not None:
                err = (proc.stderr.read() if proc.stderr else "").strip().splitlines()
                return fail(f"Rerun's web viewer did not start (ports {port}, {grpc_port}): {err[-1] if err else f'exit code {proc.returncode}'}")
            if time.monotonic() > deadline:
                return fail(f"Rerun's web viewer did not answer on {host}:{port} within 20 s")
            time.sleep(0.1)
        grpc_url = f"rerun+http://{host}:{grpc_port}/proxy"
        _send_recordings(files, grpc_url)
        print(f"Rerun web viewer: http://{host}:{port}/?url={quote(grpc_url, safe='')}")
        print(f"gRPC server:      {grpc_url}  (native viewer: rerun --connect {grpc_url})")
        print(f"serving {len(files)} recording(s); Ctrl-C to stop", flush=True)
        proc.wait()
        return 0 if proc.returncode in (0, -signal.SIGINT, -signal.SIGTERM) else fail(f"rerun exited with code {proc.returncode}")
    except KeyboardInterrupt:
        return 0
    finally:
        signal.signal(signal.SIGTERM, previous)
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _send_recordings(files: list[Path], grpc_url: str) -> None:
    """Send every recording (same application and recording ids) and the capsviz blueprint to ``grpc_url``."""
    import rerun as rr

    from capsviz.sinks import build_blueprint
    from capsviz.trace import schema as s
    from capsviz.trace.rrd import open_recording

    for path in files:
        opened = open_recording(path)
        cameras = s.CAMERA in {str(p) for p in opened.store.schema().entity_paths()}
        rec = rr.RecordingStream(opened.application_id, recording_id=opened.recording_id)
        rec.connect_grpc(grpc_url)
        rec.send_blueprint(build_blueprint(cameras=cameras))
        rec.send_chunks(opened.store)
        rec.flush()
        rec.disconnect()


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt
