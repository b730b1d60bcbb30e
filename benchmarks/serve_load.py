"""Load test of ``team-vla serve``: N concurrent robots against an official-style baseline.

Settings, each a server process on a free 127.0.0.1 port, alternated within every round:

* ``official``: what the official server does, one request at a time: the plain model
  (``--method none``), ``--max-batch 1``, one preparing worker;
* ``team-b1``: TEAM (``--method``), still one request per forward;
* ``team-b<N>``: TEAM with batching (``--max-batch N``, the last of ``--max-batch``), its
  requests prepared by ``--workers`` threads beside the forward.

``--clients`` threads (one episode each) send ``--requests`` observations each, all
distinct, as the official LIBERO client prepares them (rotated, JPEG round trip, resized to
224: ``image_mode`` prepared), and time every answer. Then every answer is checked against
a direct ``predict_action`` call on the raw frames in this process (each client's frames
in order, its own fresh method state: what the server promises per episode). Ratios are
taken within each round (same minute of machine noise), medians over rounds. Bounded: a
fixed number of requests, a per-request timeout and a ``--deadline-s`` for the whole run.

    python benchmarks/serve_load.py --json results/serve_load.json
    python benchmarks/serve_load.py --checkpoint /data/openvla-7b-oft-finetuned-libero-spatial --dtype bfloat16

p99 over C x R requests per setting is close to the maximum when C x R is small.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from team_vla.bench.timing import environment, write_json
from team_vla.models.prismatic.image import official_client_frame
from team_vla.serve import PolicyClient
from team_vla.serve.process import ServerProcess

TOL = dict(rtol=1e-4, atol=1e-4)


def observation(client: int, step: int, size: int) -> dict[str, Any]:
    """A distinct observation per (client, step): raw env frames and what the official client sends."""
    rng = np.random.default_rng([client + 1, step])
    raw = [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(2)]
    return {
        "raw": raw,
        "images": [official_client_frame(f) for f in raw],
        "state": rng.normal(size=8),
        "instruction": f"robot {client}: pick up the object number {step}",
    }


def settings(args: argparse.Namespace) -> list[tuple[str, str, int, int]]:
    """(name, method, max batch, workers) of each setting, the official-style baseline first."""
    batches = [int(b) for b in args.max_batch.split(",")]
    out = [("official", "none", 1, 1)]
    out += [(f"{args.method}-b{b}", args.method, b, args.workers if b > 1 else 1) for b in batches]
    return out


def run_setting(args: argparse.Namespace, setting: tuple[str, str, int, int], deadline: float,
                observations: dict[tuple[int, int], dict[str, Any]]) -> dict[str, Any]:
    name, method, max_batch, workers = setting
    model = ["--checkpoint", args.checkpoint] if args.checkpoint else ["--random-model", args.random_model]
    extra = ["--dtype", args.dtype] if args.dtype else []
    server = ServerProcess(
        *model, "--method", method, "--suite", args.suite, "--device", args.device, *extra,
        "--max-batch", str(max_batch), "--max-wait-ms", str(args.max_wait_ms), "--workers", str(workers),
        "--max-queue", str(max(64, args.clients * 2)),
    )
    answers: dict[tuple[int, int], np.ndarray] = {}
    latencies: list[float] = []
    batch_sizes: list[int] = []
    errors: list[str] = []
    lock = threading.Lock()
    try:
        warm = observation(-1, 0, args.image_size)
        for _ in range(2):
            PolicyClient(server.url, timeout=args.timeout_s).act(warm["images"], warm["instruction"], warm["state"])
        start = threading.Barrier(args.clients + 1)

        def robot(c: int) -> None:
            client = PolicyClient(server.url, timeout=args.timeout_s)
            start.wait()
            for r in range(args.requests):
                if time.monotonic() > deadline:
                    with lock:
                        errors.append(f"client {c}: deadline reached before request {r}")
                    return
                o = observations[(c, r)]
                t0 = time.perf_counter()
                try:
                    chunk = client.act(o["images"], o["instruction"], o["state"], f"client-{c}", reset=r == 0)
                except Exception as e:  # noqa: BLE001 - counted and reported
                    with lock:
                        errors.append(f"client {c} request {r}: {e}")
                    return
                ms = (time.perf_counter() - t0) * 1e3
                with lock:
                    answers[(c, r)] = chunk
                    latencies.append(ms)
                    batch_sizes.append(int(client.last_stats.get("batch_size", 0)))

        threads = [threading.Thread(target=robot, args=(c,), daemon=True) for c in range(args.clients)]
        for t in threads:
            t.start()
        start.wait()
        t0 = time.perf_counter()
        for t in threads:
            t.join(max(0.0, deadline - time.monotonic()) + args.timeout_s)
        wall = time.perf_counter() - t0
    finally:
        code = server.terminate()
    lat = np.asarray(latencies)
    return {
        "setting": name,
        "method": method,
        "workers": workers,
        "max_batch": max_batch,
        "requests": len(latencies),
        "errors": errors,
        "server_exit": code,
        "wall_s": wall,
        "throughput_rps": len(latencies) / wall if wall > 0 else 0.0,
        "latency_ms": {
            "p50": float(np.percentile(lat, 50)) if lat.size else None,
            "p99": float(np.percentile(lat, 99)) if lat.size else None,
            "mean": float(lat.mean()) if lat.size else None,
        },
        "mean_batch": float(np.mean(batch_sizes)) if batch_sizes else None,
        "_answers": answers,
    }


def reference_policy(args: argparse.Namespace, method: str) -> Any:
    """The served policy, built in this process (after the servers stopped: one model in memory)."""
    from team_vla.families import PolicySpec, build_policy

    return build_policy(PolicySpec(
        checkpoint=args.checkpoint, random_model=None if args.checkpoint else args.random_model, method=method,
        suite=args.suite, device=args.device, dtype=args.dtype,
    ))


def check(args: argparse.Namespace, runs: list[dict[str, Any]], observations: dict[tuple[int, int], dict[str, Any]],
          method: str, policy: Any) -> float:
    """Largest |served - direct| over the answers of ``method``'s runs; raises if one is missing or wrong."""
    worst = 0.0
    mine = [s for s in runs if s["method"] == method]
    for c in range(args.clients):
        policy.reset()  # the client's episode: its own fresh method state
        for r in range(args.requests):
            o = observations[(c, r)]
            direct = policy.model.predict_action(o["raw"], o["instruction"], o["state"], unnorm_key=policy.unnorm_key)
            for s in mine:
                got = s["_answers"].get((c, r))
                if got is None:
                    raise SystemExit(f"{s['setting']}: no answer for client {c} request {r}")
                np.testing.assert_allclose(got, direct, **TOL, err_msg=f"{s['setting']} client {c} request {r}")
                worst = max(worst, float(np.abs(got - direct).max()))
    return worst


def in_process_split(args: argparse.Namespace, policy: Any, rounds: int = 3) -> dict[str, float]:
    """Where a request's time goes, without HTTP: 8 single calls vs one batch of 8, and the
    processor (image pipeline + tokenizer) alone, alternating, medians over ``rounds``."""
    obs = [observation(c, 0, args.image_size) for c in range(8)]
    images, texts = [o["raw"] for o in obs], [o["instruction"] for o in obs]
    states = np.stack([o["state"] for o in obs])
    model, key = policy.model, policy.unnorm_key
    samples: dict[str, list[float]] = {"singles_ms": [], "batch_ms": [], "processor_ms": []}
    for _ in range(rounds):
        t0 = time.perf_counter()
        for i in range(8):
            model.predict_action(images[i], texts[i], states[i], unnorm_key=key)
        samples["singles_ms"].append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        model.predict_action(images, texts, states, unnorm_key=key)
        samples["batch_ms"].append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        model.processor(images, texts)
        samples["processor_ms"].append((time.perf_counter() - t0) * 1e3)
    return {k: float(np.median(v)) for k, v in samples.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    model = parser.add_mutually_exclusive_group()
    model.add_argument("--checkpoint", default=None, help="real weights (default: the tiny random model)")
    model.add_argument("--random-model", default="tiny")
    parser.add_argument("--method", default="team", help="the method of the settings beside the baseline")
    parser.add_argument("--suite", default="libero_spatial")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default=None)
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--requests", type=int, default=8, help="requests per client")
    parser.add_argument("--max-batch", default="1,8", help="comma-separated --max-batch of the method's settings")
    parser.add_argument("--workers", type=int, default=2, help="preparing threads of the batched settings")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds of all settings")
    parser.add_argument("--max-wait-ms", type=float, default=5.0)
    parser.add_argument("--image-size", type=int, default=256, help="side of the square raw camera frames")
    parser.add_argument("--timeout-s", type=float, default=300.0, help="per request")
    parser.add_argument("--deadline-s", type=float, default=1800.0, help="for the whole run")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    if not (1 <= args.clients <= 64 and 1 <= args.requests <= 1000 and 1 <= args.rounds <= 20):
        raise SystemExit("--clients must be 1..64, --requests 1..1000, --rounds 1..20")
    deadline = time.monotonic() + args.deadline_s
    plan = settings(args)
    observations = {(c, r): observation(c, r, args.image_size) for c in range(args.clients) for r in range(args.requests)}
    load_before = os.getloadavg()
    # settings alternate within each round, so a noisy minute hits all of them
    runs = [run_setting(args, s, deadline, observations) for _ in range(args.rounds) for s in plan]
    load_after = os.getloadavg()
    failed = [e for s in runs for e in s["errors"]] + [
        f"{s['setting']}: server exit {s['server_exit']}" for s in runs if s["server_exit"] != 0
    ]
    if failed:
        raise SystemExit("load test failed:\n" + "\n".join(failed[:20]))
    # on a worker thread, as the server runs its model (on this VM, torch calls on the main
    # thread were several times slower than on a fresh thread in some measurements)
    worst: dict[str, float] = {}
    with ThreadPoolExecutor(1) as pool:
        for method in sorted({s[1] for s in plan}):
            policy = reference_policy(args, method)
            worst[method] = pool.submit(check, args, runs, observations, method, policy).result()
        split = pool.submit(in_process_split, args, policy).result()
    total = args.clients * args.requests
    print(f"{args.clients} clients x {args.requests} requests = {total} per setting and round, {args.rounds} round(s); "
          f"model {args.checkpoint or 'random:' + args.random_model}, device {args.device}, "
          f"max wait {args.max_wait_ms:g} ms, raw frames {args.image_size}x{args.image_size} sent prepared (224)")
    print(f"load average (1 min) {load_before[0]:.1f} before, {load_after[0]:.1f} after; {os.cpu_count()} CPUs")
    print(f"{'round':>5} {'setting':>10} {'p50 ms':>9} {'p99 ms':>9} {'mean ms':>9} {'req/s':>8} {'mean batch':>10}")
    for i, s in enumerate(runs):
        lat = s["latency_ms"]
        print(f"{i // len(plan):>5} {s['setting']:>10} {lat['p50']:>9.1f} {lat['p99']:>9.1f} {lat['mean']:>9.1f} "
              f"{s['throughput_rps']:>8.2f} {s['mean_batch']:>10.2f}")
    ratios: dict[str, dict[str, Any]] = {}
    for j, (name, *_rest) in enumerate(plan[1:], start=1):
        per_round = [(runs[r * len(plan)], runs[r * len(plan) + j]) for r in range(args.rounds)]
        tput = [y["throughput_rps"] / x["throughput_rps"] for x, y in per_round]
        p50 = [y["latency_ms"]["p50"] / x["latency_ms"]["p50"] for x, y in per_round]
        ratios[name] = {"throughput_vs_official": float(np.median(tput)), "throughput_per_round": tput,
                        "p50_latency_vs_official": float(np.median(p50)), "p50_per_round": p50}
        print(f"{name} vs official (within-round ratios, median [min..max] over rounds): throughput "
              f"x{np.median(tput):.2f} [{min(tput):.2f}..{max(tput):.2f}], p50 latency x{np.median(p50):.2f}")
    print(f"in process on one worker thread, no HTTP (medians of 3): 8 single predict_action calls {split['singles_ms']:.0f} ms, one batch "
          f"of 8 {split['batch_ms']:.0f} ms (x{split['singles_ms'] / split['batch_ms']:.2f}); of which the processor "
          f"(image pipeline + tokenizer, per frame) {split['processor_ms']:.0f} ms for 8")
    print(f"all {total * len(runs)} answers matched their own request's direct predict_action call on the raw frames "
          f"(largest |difference| {', '.join(f'{m} {w:.2e}' for m, w in worst.items())})")
    write_json(args.json, {
        "benchmark": "serve_load",
        "args": {k: v for k, v in vars(args).items()},
        "settings": [dict(zip(("name", "method", "max_batch", "workers"), s)) for s in plan],
        "runs": [{k: v for k, v in s.items() if not k.startswith("_")} for s in runs],
        "ratios_vs_official": ratios,
        "max_abs_diff_vs_direct": worst,
        "in_process_split_ms": split,
        "load_average_1min": {"before": load_before[0], "after": load_after[0]},
        "environment": environment(),
    })


if __name__ == "__main__":
    sys.exit(main())
