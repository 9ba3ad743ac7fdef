"""The options the commands share, defined once: each flag's name, help text and check.

``add_run_options`` registers the run options (task, policy, scene, method, alpha, gamma, N, gate, trigger
rate, device, seed, episodes) and ``add_server_options`` the ports and bind address, on any command that
has them. ``check_run_options`` and the ``check_*`` helpers validate before anything heavy is imported or
anything is written; each raises ``OptionError`` with one line that names the option and the fix.
Cheap to import: the presets, gates and tasks come from registries that import no torch or mujoco.
"""

from __future__ import annotations

import argparse
import math
import os
import socket
import sys
from pathlib import Path
from typing import Any

from capsviz.caps.config import GATE_METRICS, MAX_ALPHA, PAPER_METHODS, PRESETS, PROPOSAL_TEMPERATURES

MAX_EPISODES = 1_000_000
"""Most episodes one command runs: the seeds are held in memory, and a run this long takes days."""
MAX_SEED = 2**63 - 1
"""Largest episode seed: seeds are stored as int64 (results tables, recordings' properties)."""
MAX_N_MCMC = 10_000
"""Largest System-2 budget from the command line: every iteration of every gated chunk is kept in the
decision's trace (and in the recording), so memory grows with N."""
CALIBRATION_HELP = "calibrated on 50 greedy episodes so that the gate fires on --trigger-rate of their chunks"

SCENE_HELP = ("MJCF file to use instead of the task's bundled scene (scenes/<task>.xml); it must keep the task's "
              "named parts (bodies, sites, joints, actuators, welds)")  # fmt: skip


ENV_HELP = ("your own MuJoCo environment instead of --task: a registered gymnasium id (e.g. InvertedPendulum-v5) or "
            "module:factory returning a gymnasium env whose unwrapped holds MuJoCo model and data")  # fmt: skip
POLICY_HELP = ("checkpoint folder, or module:factory returning your own TokenModel (capsviz.caps.TokenModel; required "
               "with --env) (default: the task's shipped checkpoint)")  # fmt: skip


class OptionError(ValueError):
    """A bad command-line value; the message is the one line the command prints."""


def fail(command: str, message: str) -> int:
    """Print ``capsviz COMMAND: MESSAGE`` on stderr (one line) and return exit code 2."""
    print(f"capsviz {command}: {' '.join(str(message).split())}", file=sys.stderr)
    return 2


def add_run_options(
    parser: argparse.ArgumentParser,
    *,
    task_default: str | None = None,
    many_methods: bool = False,
    method_default: str = "caps",
    episodes_default: int | None = None,
    episodes_required: bool = False,
    episodes_help: str = "number of episodes (seeds --seed, --seed + 1, ...)",
    n_mcmc_default: int | None = None,
    alpha_default: float | None = None,
) -> None:
    """Register the run options on ``parser``; the defaults differ per command, the flags and help do not."""
    if task_default is None:  # "{tasks}" is filled in by the CLI's parser when help is shown
        parser.add_argument("--task", default=None, metavar="TASK", help="bundled task: {tasks} (this or --env is required)")
    else:  # the default is filled in by check_env_options, so that --task given with --env can be told from it
        parser.add_argument("--task", default=None, metavar="TASK", help=f"bundled task: {{tasks}} (default {task_default})")
        parser.set_defaults(task_default=task_default)
    parser.add_argument("--env", default=None, metavar="ENV", help=ENV_HELP)
    parser.add_argument("--policy", default=None, metavar="DIR|MODULE:FACTORY", help=POLICY_HELP)
    parser.add_argument("--scene", type=path_arg, default=None, metavar="PATH", help=SCENE_HELP)
    methods = ", ".join(PRESETS)
    if many_methods:
        parser.add_argument("--methods", nargs="+", default=None, metavar="METHOD", help=f"method presets: {methods} (default: {', '.join(PAPER_METHODS)})")
    else:
        parser.add_argument("--method", default=method_default, metavar="METHOD",
                            help=f"method preset: {methods} (default {method_default})")  # fmt: skip
    episodes = f"{episodes_help} (default {episodes_default})" if episodes_default is not None else episodes_help
    parser.add_argument("--episodes", type=int, default=episodes_default, required=episodes_required,
                        help=f"{episodes}; 1 to {MAX_EPISODES:,}")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode, 0 to 2**63 - 1 (default 0)")
    n_default = f"default {n_mcmc_default}" if n_mcmc_default is not None else "default: the preset's"
    parser.add_argument("--n-mcmc", type=int, default=n_mcmc_default, metavar="N",
                        help=f"System-2 budget N: MH steps or samples per gated chunk, 0 to {MAX_N_MCMC:,} ({n_default})")  # fmt: skip
    a_default = f"default {alpha_default:g}" if alpha_default is not None else "default: the preset's"
    parser.add_argument("--alpha", type=float, default=alpha_default,
                        help=f"sharpening exponent of p^alpha, 1 to {MAX_ALPHA:g} ({a_default}; mh_alpha1 keeps 1)")  # fmt: skip
    parser.add_argument("--proposal-temp", type=proposal_temperature, default=None, metavar="T",
                        help="temperature System 2 resamples a suffix at: 1/alpha (the paper's text; q ∝ p^alpha, sharp), alpha "
                             "(its Algorithm 1; q ∝ p^(1/alpha), exploring) or a number > 0; exact for every T "
                             "(default: the preset's, 1/alpha)")  # fmt: skip
    parser.add_argument("--gamma", type=float, default=None, help=f"gate threshold (default: {CALIBRATION_HELP})")
    parser.add_argument("--gate", default=None, metavar="GATE",
                        help=f"gate metric of gated caps: {', '.join(GATE_METRICS)} (default: the preset's, mean_entropy)")  # fmt: skip
    parser.add_argument("--trigger-rate", type=float, default=0.25, metavar="RATE",
                        help="target trigger rate of the gamma calibration, in (0, 1) (default 0.25)")  # fmt: skip
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="policy device (default cpu)")
    parser.add_argument("--threads", type=int, default=1, metavar="N", help=THREADS_HELP)


THREADS_HELP = ("torch threads of the policy on the CPU (default 1: the policies are small, and more threads contend with the "
                "recording process and other jobs; recorded in each recording, since the decisions' floats depend on it)")  # fmt: skip


def add_redecide_options(parser: argparse.ArgumentParser) -> None:
    """``--threads`` and ``--device`` of a command that decides recorded chunks again (replay, branch, explain):
    the run options' flags, defaulting to what the recording was decided with."""
    parser.add_argument("--threads", type=int, default=None, metavar="N",
                        help="torch threads (default: the recording's, so that its decisions are decided again bit for bit)")  # fmt: skip
    parser.add_argument("--device", default=None, choices=("cpu", "cuda"), help="policy device (default: the recording's, where available)")


def restore_decided_with(command: str, args: argparse.Namespace, recorded: Any, *, compared: bool = True) -> tuple[str, bool]:
    """Decide as ``recorded`` (a ``DecisionSettings`` or None) did, except where ``--threads`` / ``--device``
    say otherwise: sets torch's threads, prints one line on stderr per setting that differs, and returns the
    device and whether decisions decided again must equal their recording bit for bit (``compared``: the
    command compares them, as replay does). Raises ``OptionError``."""
    from capsviz.caps import CapsInputError
    from capsviz.runtime.determinism import exact, restore

    threads = getattr(args, "threads", None)
    if threads is not None:
        check_threads(threads)
    try:
        device, notes = restore(recorded, threads=threads, device=getattr(args, "device", None), compared=compared)
    except CapsInputError as exc:
        raise OptionError(str(exc)) from None
    for note in notes:
        print(f"capsviz {command}: {note}", file=sys.stderr)
    return device, exact(recorded, notes)


def check_run_options(args: argparse.Namespace) -> None:
    """Validate the run options ``add_run_options`` registered; raises ``OptionError``."""
    check_env_options(args)
    for method in getattr(args, "methods", None) or [getattr(args, "method", "caps")]:
        if method not in PRESETS:
            raise OptionError(f"unknown method {method!r}; choose from {', '.join(PRESETS)}")
    if args.gate is not None and args.gate not in GATE_METRICS:
        raise OptionError(f"unknown gate {args.gate!r}; choose from {', '.join(GATE_METRICS)}")
    check_episodes(args.episodes, args.seed)
    check_threads(getattr(args, "threads", 1))
    if args.n_mcmc is not None and not 0 <= args.n_mcmc <= MAX_N_MCMC:
        raise OptionError(f"--n-mcmc must be in 0..{MAX_N_MCMC:,} (System 2 keeps every iteration of every gated "
                          f"chunk in memory), got {args.n_mcmc}")  # fmt: skip
    if args.alpha is not None and not (math.isfinite(args.alpha) and 1.0 <= args.alpha <= MAX_ALPHA):
        raise OptionError(f"--alpha must be a number from 1 to {MAX_ALPHA:g}, got {args.alpha!r}")
    if args.gamma is not None and not math.isfinite(args.gamma):
        raise OptionError(f"--gamma must be a finite number, got {args.gamma!r}")
    if not (math.isfinite(args.trigger_rate) and 0.0 < args.trigger_rate < 1.0):
        raise OptionError(f"--trigger-rate must be strictly between 0 and 1, got {args.trigger_rate!r}")
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise OptionError("--device cuda: no CUDA device is available here; use --device cpu")


def check_threads(threads: int) -> None:
    """``--threads`` in 1..4 x this machine's CPUs; raises ``OptionError``."""
    if not 1 <= threads <= (os.cpu_count() or 1) * 4:
        raise OptionError(f"--threads must be in 1..{(os.cpu_count() or 1) * 4} (this machine has {os.cpu_count()} CPUs), got {threads}")


def check_env_options(args: argparse.Namespace) -> None:
    """``--task`` or ``--env`` (which then becomes the run's task name), with what each allows; raises ``OptionError``."""
    from capsviz.envs.registry import TASKS

    env = getattr(args, "env", None)
    if env is None:
        args.task = args.task or getattr(args, "task_default", None)
        if args.task is None:
            raise OptionError(f"give --task (a bundled task: {', '.join(TASKS)}) or --env (your own gymnasium MuJoCo env)")
        if args.task not in TASKS:
            raise OptionError(f"unknown task {args.task!r}; valid tasks: {', '.join(TASKS)} (your own env: --env)")
        return
    from capsviz.factories import is_factory_spec

    if args.task is not None or env in TASKS:
        raise OptionError(f"--env {env}: give --task (a bundled task) or --env (your own env), not both")
    if args.policy is None or not is_factory_spec(args.policy):
        raise OptionError(f"--env {env} needs --policy module:factory (a callable returning your TokenModel); the "
                          "shipped checkpoints only run the bundled tasks")  # fmt: skip
    if getattr(args, "scene", None) is not None:
        raise OptionError("--scene replaces a bundled task's scene; with --env the scene is your env's own")
    if getattr(args, "cameras", False):
        raise OptionError(f"--cameras records the bundled tasks' top camera; it is not available with --env {env}")
    args.task = env


def check_episodes(episodes: int | None, seed: int) -> None:
    """``episodes`` (None: unbounded) in 1..MAX_EPISODES, and every seed from ``seed`` in 0..MAX_SEED."""
    if episodes is not None and not 1 <= episodes <= MAX_EPISODES:
        raise OptionError(f"--episodes must be in 1..{MAX_EPISODES:,}, got {episodes}")
    if seed < 0:
        raise OptionError(f"--seed must be >= 0, got {seed}")
    last = seed + (episodes or 1) - 1
    if last > MAX_SEED:
        raise OptionError(f"--seed {seed} with --episodes {episodes or 1} reaches seed {last}, beyond 2**63 - 1 "
                          f"(seeds are stored as int64); use --seed {MAX_SEED - (episodes or 1) + 1} or lower")  # fmt: skip


MUJOCO_GL_VALUES = ("egl", "osmesa", "glfw", "glx", "", "enable", "enabled", "on", "true", "1",
                    "disable", "disabled", "off", "false", "0")  # fmt: skip
"""What MuJoCo accepts in MUJOCO_GL on Linux; anything else makes ``import mujoco`` raise."""


def check_mujoco_gl() -> None:
    """MUJOCO_GL holds a value MuJoCo accepts (every command imports mujoco; a bad value fails that import)."""
    value = os.environ.get("MUJOCO_GL")
    if value is not None and value.strip().lower() not in MUJOCO_GL_VALUES:
        raise OptionError(f"MUJOCO_GL={value!r} is not a value MuJoCo accepts; use MUJOCO_GL=egl (or osmesa), or unset it")


def check_cameras() -> None:
    """Camera frames need an off-screen OpenGL that MuJoCo knows (MUJOCO_GL=egl or osmesa here)."""
    if "MUJOCO_GL" not in os.environ:  # capsviz.sim sets egl before mujoco is imported
        return
    value = os.environ["MUJOCO_GL"].strip().lower()
    if value in ("egl", "osmesa") or value in ("glfw", "glx") and os.environ.get("DISPLAY"):
        return
    got = f"MUJOCO_GL={value!r}"
    raise OptionError(f"--cameras renders with MuJoCo's off-screen OpenGL: set MUJOCO_GL=egl (or osmesa); got {got}")


def check_output_file(path: Path, flag: str, *, overwrite: bool = False) -> None:
    """``path`` can be written as a file that is not something else's: not a directory, a device, pipe or
    socket, a recording (unless ``overwrite``: the user's ``--overwrite``), or a file of a run directory
    (its results, manifest, recordings or journals), in a directory that exists or can be made and that
    accepts a new file."""
    if path.is_dir():
        raise OptionError(f"{flag} {path} is a directory; give a file name such as {path / 'eval.json'}")
    if path.exists() and not path.is_file():
        raise OptionError(f"{flag} {path} is not a regular file (a device, pipe or socket); give a file name")
    if path.is_file() and is_recording(path) and not overwrite:
        raise OptionError(f"{flag} {path} is a Rerun recording; give a new file name (a recording is never replaced by an output)")
    if (path.exists() or path.is_symlink()) and is_run_file(path):
        raise OptionError(f"{flag} {path} is a file of the run directory {path.parent}; give a path outside it")
    if path.exists() and not os.access(path, os.W_OK):
        raise OptionError(f"{flag} {path} is not writable")
    check_writable_dir(path.parent, flag, shown=path)


def is_recording(path: Path) -> bool:
    """Whether ``path`` starts with Rerun's ``.rrd`` header (whatever its name)."""
    from capsviz.trace.rrd import is_rrd

    return is_rrd(path)


def is_run_file(path: Path) -> bool:
    """Whether ``path`` is one of the files a run writes, in a directory that holds a run (episode files or a
    manifest beside it)."""
    from capsviz.apps.episode_store import MANIFEST
    from capsviz.sinks.run_dir import run_files
    from capsviz.trace.schema import EPISODE_GLOB

    folder = path.parent
    holds_a_run = any(folder.glob(EPISODE_GLOB)) or (folder / MANIFEST).exists()
    return holds_a_run and (path in run_files(folder) or path.name == MANIFEST)


def path_arg(text: str) -> Path:
    """An argparse ``type`` for paths: ``""`` is refused, not taken as the current directory."""
    if not text.strip():
        raise argparse.ArgumentTypeError("an empty path; give a file or directory name ('.' for the current directory)")
    return Path(text)


def check_save_file(path: Path, *, overwrite: bool, flag: str = "--save") -> None:
    """``path`` can take a new .rrd file: it ends in .rrd, and is not an existing file unless ``overwrite``."""
    if path.is_dir():
        raise OptionError(f"{flag} {path} is a directory; give a file name such as {path / 'live.rrd'}")
    if path.suffix != ".rrd":
        raise OptionError(f"{flag} {path}: give a file name ending in .rrd, such as {path.with_suffix('.rrd').name}")
    if path.exists() and not path.is_dir() and not overwrite:
        raise OptionError(f"{flag} {path} already exists; add --overwrite to replace it, or give a new file name")
    check_output_file(path, flag, overwrite=overwrite)


def check_output_dir(path: Path, flag: str) -> None:
    """``path`` is (or can be made as) a directory that accepts new files."""
    if path.exists() and not path.is_dir():
        raise OptionError(f"{flag} {path} exists and is not a directory")
    check_writable_dir(path, flag, shown=path)


def check_writable_dir(directory: Path, flag: str, *, shown: Path) -> None:
    """Create and remove a probe file in ``directory`` (or, when it does not exist yet, in its nearest
    existing parent): permission bits, read-only mounts and immutable flags all answer the same way."""
    existing = Path(os.path.abspath(directory))
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise OptionError(f"{flag} {shown}: {existing} is not a directory")
    import tempfile

    try:
        fd, probe = tempfile.mkstemp(prefix=".capsviz-probe-", dir=existing)
    except OSError as exc:
        raise OptionError(f"{flag} {shown}: cannot write in {existing} ({exc.strerror or exc}); choose another path") from None
    os.close(fd)
    os.unlink(probe)


def add_server_options(
    parser: argparse.ArgumentParser, *, viser_port: int | None = 8080, web_port: int | None = 9090, grpc_port: int | None = 9876,
    web_help: str = "Rerun web viewer port", grpc_help: str = "Rerun gRPC server port",
) -> None:  # fmt: skip
    """``--host`` and the ports a command serves on; the same names (and meaning) in every command."""
    parser.add_argument("--host", default="127.0.0.1",
                        help="address every server binds to (default 127.0.0.1; 0.0.0.0 exposes them, unauthenticated)")  # fmt: skip
    if viser_port is not None:
        parser.add_argument("--viser-port", type=int, default=viser_port, metavar="PORT",
                            help=f"viser view port (default {viser_port}; a busy port moves to the next)")  # fmt: skip
    if web_port is not None:
        parser.add_argument("--web-port", type=int, default=web_port, metavar="PORT", help=f"{web_help} (default {web_port})")
    if grpc_port is not None:
        parser.add_argument("--grpc-port", type=int, default=grpc_port, metavar="PORT", help=f"{grpc_help} (default {grpc_port})")


def check_host(host: str) -> str:
    """``--host`` as an IP address the servers can bind (``localhost`` is 127.0.0.1); raises ``OptionError``."""
    import ipaddress

    if host == "localhost":
        return "127.0.0.1"
    try:
        return str(ipaddress.ip_address(host))
    except ValueError:
        raise OptionError(f"--host {host!r} is not an IP address; use 127.0.0.1 (default), 0.0.0.0 or an address of this machine") from None


def check_port_number(port: int, flag: str) -> None:
    if not 1 <= port <= 65535:
        raise OptionError(f"{flag} must be in 1..65535, got {port}")


def check_port(host: str, port: int, flag: str) -> None:
    """``port`` is a valid TCP port that nothing listens on at ``host`` (checked by binding it)."""
    check_port_number(port, flag)
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise OptionError(f"--host {host!r} is not an address of this machine ({exc.strerror})") from None
    family, _, _, _, address = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a port in TIME_WAIT is free to a server
        try:
            probe.bind(address)
        except OSError as exc:
            reason = "is already in use" if exc.errno == 98 else f"cannot be bound ({exc.strerror})"
            raise OptionError(f"port {port} on {host} {reason}; pass another {flag}") from None


def check_viewer_url(url: str, flag: str = "--connect") -> None:
    """``url`` is a Rerun gRPC URL (``rerun+http://HOST:PORT/proxy``) at which something listens."""
    from urllib.parse import urlsplit

    from capsviz.apps.rerun_web import listening

    parts = urlsplit(url)
    try:
        host, port = parts.hostname, parts.port
    except ValueError:  # a port that is not a number
        host = port = None
    if not parts.scheme.startswith("rerun") or host is None or port is None:
        raise OptionError(f"{flag} {url!r} is not a Rerun gRPC URL such as rerun+http://127.0.0.1:9876/proxy")
    if not listening(host, port):
        raise OptionError(f"no Rerun viewer answers at {url}; start one ('rerun') or pass its URL to {flag}")


def proposal_temperature(text: str) -> str | float:
    """``--proposal-temp``: ``1/alpha``, ``alpha`` or a finite number > 0 (argparse names the flag in its error)."""
    if text in PROPOSAL_TEMPERATURES:
        return text
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r} is not 1/alpha, alpha or a number > 0")
    return value


def build_config(args: argparse.Namespace, method: str):  # -> CapsConfig
    """The method preset with the run options the user gave (N, alpha, gamma, gate); raises ``OptionError``."""
    from capsviz.caps import CapsInputError, preset

    given = {"n_mcmc": args.n_mcmc, "alpha": args.alpha, "gamma": args.gamma, "gate": args.gate,
             "proposal_temperature": getattr(args, "proposal_temp", None)}  # fmt: skip
    overrides = {k: v for k, v in given.items() if v is not None}
    try:
        return preset(method, **overrides)
    except CapsInputError as exc:
        raise OptionError(str(exc)) from None


def load_run(args: argparse.Namespace) -> tuple[Path | None, Any]:
    """The checked ``--scene`` (None: the bundled one) and the loaded ``--policy`` for ``--task`` on
    ``--device``; raises ``OptionError`` for a scene or checkpoint that cannot run the task."""
    from capsviz.envs import check_scene
    from capsviz.factories import FactoryError, is_factory_spec, load_policy_for
    from capsviz.policy.checkpoints import CheckpointError, load_policy
    from capsviz.sim import SceneError

    import torch

    torch.set_num_threads(getattr(args, "threads", 1))
    try:
        scene = None if args.scene is None else check_scene(args.task, args.scene)
        if args.policy is not None and is_factory_spec(args.policy):
            policy = load_policy_for(args.task, args.policy)
        else:
            policy = load_policy(args.policy or args.task, device=args.device, task=args.task)
    except (SceneError, CheckpointError, FactoryError) as exc:
        raise OptionError(str(exc)) from None
    return scene, policy


def with_default_gamma(command: str, args: argparse.Namespace, policy: Any, config: Any, scene: Path | None) -> Any:
    """``config`` with gamma calibrated when the user gave no ``--gamma`` and the method gates on a
    threshold (at ``--trigger-rate``), saying so in one line on stderr."""
    if args.gamma is not None:
        return config
    from capsviz.apps.evaluate import CALIBRATION_EPISODES, with_calibrated_gamma

    config, calibrated = with_calibrated_gamma(args.task, policy, config, scene, target_rate=args.trigger_rate)
    if calibrated:
        print(f"capsviz {command}: gamma {config.gamma:.4g} (calibrated: the gate fires on {args.trigger_rate:.0%} of "
              f"the chunks of {CALIBRATION_EPISODES} greedy episodes; --gamma sets it)", file=sys.stderr)  # fmt: skip
    return config
