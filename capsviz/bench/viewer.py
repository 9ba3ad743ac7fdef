"""Server-side cost of the viser view per control step (target: <= 30 ms on the bundled scenes).

Run: ``capsviz bench viewer [--task stack] [--method caps_always] [--episodes 2] [--clients 1]``. It runs
real episodes (with lookahead ghosts) into ``EpisodeTrace``s, then replays every step into a
``TraceView`` on a real viser server, as the live app does after each step, with ``--clients`` headless
websocket clients connected so the messages are really serialised and sent. It prints the median, 95th
percentile and largest milliseconds per step update, for steps that start a gated chunk (ghosts redrawn)
and for the others, plus selecting a proposal, next to the loop's own milliseconds per step.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import threading
import time

import numpy as np

from capsviz.caps import preset
from capsviz.runtime import run_episodes
from capsviz.trace import TraceCollector

TARGET_MS = 30.0


def _connect_clients(port: int, n: int) -> list[int]:
    """Headless websocket clients that keep reading what the server sends (so sends are not skipped);
    returns a one-element list counting the clients that received their first message."""
    import viser
    import websockets
    from websockets.typing import Subprotocol

    receiving = [0]

    async def client() -> None:
        try:
            async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[Subprotocol(f"viser-v{viser.__version__}")], max_size=None) as ws:
                await ws.recv()
                receiving[0] += 1
                while True:
                    await ws.recv()
        except (websockets.ConnectionClosed, OSError):
            return  # the server stopped

    threads: list[threading.Thread] = []
    for _ in range(n):
        t = threading.Thread(target=lambda: asyncio.run(client()), daemon=True)
        t.start()
        threads.append(t)
    return receiving


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="capsviz bench viewer", description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="stack", help="bundled task (default stack, the scene with the most bodies)")
    parser.add_argument("--method", default="caps_always", help="method preset (default caps_always: every chunk has ghosts)")
    parser.add_argument("--n-mcmc", type=int, default=10, help="System-2 budget N (default 10)")
    parser.add_argument("--episodes", type=int, default=2, help="episodes to replay (default 2)")
    parser.add_argument("--clients", type=int, default=1, help="websocket clients connected (default 1)")
    args = parser.parse_args(argv)

    import viser

    from capsviz.bench.recording import _policy
    from capsviz.viewer import TraceView

    policy, policy_note = _policy(args.task)
    collector = TraceCollector()
    t0 = time.perf_counter()
    ended = run_episodes(args.task, policy, preset(args.method, n_mcmc=args.n_mcmc), list(range(args.episodes)),
                         sinks=[collector], batch_size=1, lookahead=True)  # fmt: skip
    loop_s = time.perf_counter() - t0
    steps_total = sum(e.steps for e in ended)

    server = viser.ViserServer(host="127.0.0.1", port=8099, verbose=False)
    receiving = _connect_clients(server.get_port(), args.clients)
    view = TraceView(server)
    deadline = time.monotonic() + 10
    while receiving[0] < args.clients and time.monotonic() < deadline:
        time.sleep(0.1)
    connected = receiving[0]
    gated_ms: list[float] = []
    plain_ms: list[float] = []
    select_ms: list[float] = []
    for trace in collector.traces.values():
        view.set_trace(trace)
        starts = {c.step: c for c in trace.chunks}
        for step in range(trace.n_steps):
            t = time.perf_counter()
            view.show(step)
            server.flush()
            ms = 1e3 * (time.perf_counter() - t)
            chunk = starts.get(step)
            (gated_ms if chunk is not None and chunk.gate_fired else plain_ms).append(ms)
            if chunk is not None and len(chunk.cut):
                t = time.perf_counter()
                view.select(len(chunk.cut) - 1)
                server.flush()
                select_ms.append(1e3 * (time.perf_counter() - t))
    server.stop()
    every = gated_ms + plain_ms
    print(f"capsviz bench viewer: task {args.task}, {args.method} N={args.n_mcmc}, {policy_note}, {len(collector.traces)} "
          f"episode(s), {steps_total} steps, {connected} websocket client(s) connected")  # fmt: skip
    print(f"  loop itself (decisions + physics + lookahead): {1e3 * loop_s / max(steps_total, 1):8.2f} ms/step")
    for name, values in (("step update, gated chunk start", gated_ms), ("step update, other steps", plain_ms),
                         ("step update, all", every), ("select a proposal", select_ms)):  # fmt: skip
        if values:
            print(f"  {name:<34} median {statistics.median(values):6.2f} ms  p95 {_pct(values, 95):6.2f} ms  "
                  f"max {max(values):6.2f} ms  ({len(values)} updates)")  # fmt: skip
    worst = _pct(every, 95)
    verdict = "meets" if worst <= TARGET_MS else "MISSES"
    print(f"  p95 step update {worst:.2f} ms {verdict} the {TARGET_MS:.0f} ms target "
          f"({worst / TARGET_MS:.2f} of it)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
