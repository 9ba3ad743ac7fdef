"""Benchmarks: scripts that print costs and ratios measured side by side in one run (never unit tests).
Run them as ``capsviz bench NAME``."""

BENCHMARKS: dict[str, str] = {
    "decoder": "greedy vs CAPS (always-on, gated), prefix reuse, batch 1 vs 64",
    "lookahead": "cost of rolling K candidate chunks out from the live MuJoCo state",
    "recording": "full Rerun instrumentation (RerunSink to .rrd) vs the un-instrumented loop: %, us and bytes per step",
    "viewer": "server-side ms per step update of the viser view (target <= 30 ms), with a websocket client connected",
    "inspect": "read a 10,000-step .rrd back (index into an EpisodeTrace) and scrub it: seconds and ms per scrub",
    "hf": "transformers adapter (a LlamaForCausalLM): decode cost with its past_key_values cache vs without, batch 1 and batched",
    "explain": "explain of a failed fork episode at S = 32 (target <= 30 s) vs recording it; cost vs S and episode length",
    "scale": "recording episodes/s: local vs Ray with 1 and 2 workers, Ray's per-episode overhead, projection for W workers; resume check of 1,000 episodes",
}
