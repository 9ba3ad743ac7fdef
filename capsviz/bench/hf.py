"""The transformers adapter's decode cost with its cache (the model's own ``past_key_values``) and without
(every model call re-runs the prompt and prefix), side by side in one run. Run it as ``capsviz bench hf``.

The model is a ``LlamaForCausalLM`` from a config with random weights (the cost of a decision does not
depend on what the weights learnt, only on the trigger rate, and the settings here are greedy and always-on
CAPS), its output layer scaled so that token distributions are peaked like a trained policy's. Prompts are
random token ids of ``--prompt-len`` (an OpenVLA prompt is hundreds of image and text tokens; the bundled
fork prompt is 13). Timing is interleaved as in ``capsviz bench decoder`` (``interleaved``).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence

import torch

from capsviz.bench.decoder import interleaved
from capsviz.caps import CapsConfig, decode_chunk


def main(argv: Sequence[str] | None = None) -> int:
    from transformers import LlamaConfig, LlamaForCausalLM

    from capsviz.policy.hf import CausalLMTokenModel

    parser = argparse.ArgumentParser(prog="capsviz bench hf", description=__doc__.split("\n\n")[0])
    parser.add_argument("--hidden", type=int, default=128, help="Llama hidden size (default 128)")
    parser.add_argument("--layers", type=int, default=4, help="Llama layers (default 4)")
    parser.add_argument("--prompt-len", type=int, default=64, help="prompt tokens per context (default 64)")
    parser.add_argument("--chunk-len", type=int, default=8, help="action tokens per chunk, L (default 8)")
    parser.add_argument("--bins", type=int, default=33, help="action bins, the vocabulary's last ids (default 33)")
    parser.add_argument("--vocab", type=int, default=512, help="the model's whole vocabulary (default 512)")
    parser.add_argument("--batch", type=int, default=16, help="batch of the batched runs (default 16)")
    parser.add_argument("--contexts", type=int, default=20, help="batch-1 contexts timed per setting (default 20)")
    parser.add_argument("--repeats", type=int, default=3, help="timed rounds; the median is kept (default 3)")
    parser.add_argument("--logit-scale", type=float, default=6.0, help="scale of the random output layer (default 6)")
    parser.add_argument("--device", default="cpu", help="torch device of the model and contexts (default cpu)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's choice)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    torch.manual_seed(0)
    config = LlamaConfig(
        vocab_size=args.vocab, hidden_size=args.hidden, intermediate_size=2 * args.hidden, num_hidden_layers=args.layers,
        num_attention_heads=max(1, args.hidden // 32), max_position_embeddings=args.prompt_len + args.chunk_len + 8,
        tie_word_embeddings=False,
    )  # fmt: skip
    llama = LlamaForCausalLM(config)
    with torch.no_grad():
        llama.lm_head.weight.mul_(args.logit_scale)
    model = CausalLMTokenModel(llama, n_bins=args.bins, chunk_len=args.chunk_len, device=args.device)
    generator = torch.Generator().manual_seed(1)

    def prompts(count: int) -> dict[str, torch.Tensor]:
        ids = torch.randint(0, args.vocab - args.bins, (count, args.prompt_len), generator=generator)
        return {"input_ids": ids.to(model.device)}

    contexts = [prompts(1) for _ in range(args.contexts)]
    batch = prompts(args.batch)
    settings = [
        ("greedy", CapsConfig(method="greedy")),
        ("CAPS always-on N=5", CapsConfig(gate="always", n_mcmc=5)),
        ("CAPS always-on N=10", CapsConfig(gate="always", n_mcmc=10)),
    ]
    configs = {f"{name}|{cache}": config.with_(use_prefix_cache=cache) for name, config in settings for cache in (True, False)}

    def run(config: CapsConfig, cache: bool) -> Callable[[], object]:
        return lambda: decode_chunk(model, batch, config.with_(use_prefix_cache=cache), seeds=torch.arange(args.batch))

    runs = {f"{name}|{cache}|batch": run(config, cache) for name, config in settings for cache in (True, False)}
    parameters = sum(p.numel() for p in llama.parameters())
    print(
        f"model: LlamaForCausalLM from a config, {parameters:,} parameters ({args.layers} layers, hidden {args.hidden}), random weights "
        f"(logit scale {args.logit_scale}); prompt {args.prompt_len} tokens, L={args.chunk_len}, {args.bins} action bins of {args.vocab} ids; "
        f"device {model.device}; torch {torch.__version__}, {torch.get_num_threads()} threads"
    )
    seconds, _, batched = interleaved(model, contexts, configs, runs, args.repeats)
    print()
    header = f"{'per chunk':<24} {'batch':>5} {'with cache':>12} {'without':>12} {'without / with':>15}"
    print(header)
    print("-" * len(header))
    for name, _ in settings:
        with_, without = seconds[f"{name}|True"] / len(contexts), seconds[f"{name}|False"] / len(contexts)
        print(f"{name:<24} {1:>5} {with_ * 1e3:>9.2f} ms {without * 1e3:>9.2f} ms {without / with_:>14.2f}x")
    for name, _ in settings:
        with_, without = batched[f"{name}|True|batch"], batched[f"{name}|False|batch"]
        print(f"{name:<24} {args.batch:>5} {with_ * 1e3:>9.2f} ms {without * 1e3:>9.2f} ms {without / with_:>14.2f}x")
    greedy = seconds["greedy|True"]
    print()
    print("CAPS cost against greedy, with the cache (batch 1): " + ", ".join(f"{name} {seconds[f'{name}|True'] / greedy:.2f}x" for name, _ in settings[1:]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
