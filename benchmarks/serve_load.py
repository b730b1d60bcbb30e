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

``--protocol openpi`` (pi0 / pi0.5, default model ``pi05-tiny``): the same settings over the
openpi websocket protocol, each client one connection (one episode), its frames prepared as
openpi's LIBERO client does (rotated 180, ``resize_with_pad`` 224). The baseline is
openpi's own ``WebsocketPolicyServer`` (``openpi-server``, when installed) around the plain
pi0 policy: one observation at a time whatever the connections (its handler runs
``policy.infer`` on the event loop); ``official`` beside it is our server doing the same
(``--method none --max-batch 1``). Answers of a forward of one
are checked bit for bit against a local ``predict_action`` with the episode's seed-0 noise
stream; those of larger batches are reported (their float32 rounding differs, and a
random-weight flow amplifies it).

    python benchmarks/serve_load.py --protocol openpi --json docs/serve_load_openpi.json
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
    """(name, method, max batch, workers) of each setting, the official-style baseline first
    (with ``--protocol openpi``: openpi's own server first, if ``openpi-server`` is installed)."""
    batches = [int(b) for b in args.max_batch.split(",")]
    out = [("official", "none", 1, 1)]
    if args.protocol == "openpi" and _has_openpi_server():
        out.insert(0, ("openpi-server", "none", 1, 1))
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


def openpi_observation(client: int, step: int, size: int) -> dict[str, Any]:
    """A distinct observation per (client, step), as openpi's LIBERO client sends it."""
    from team_vla.models.pi0.protocol import libero_frame

    rng = np.random.default_rng([client + 1, step])
    raw = [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(2)]
    return {"observation/image": libero_frame(raw[0], 224), "observation/wrist_image": libero_frame(raw[1], 224),
            "observation/state": rng.normal(size=8), "prompt": f"robot {client}: pick up the object number {step}"}


#: openpi's own WebsocketPolicyServer (openpi-server, a test dependency) around our plain pi0
#: policy: argv = port, random model or checkpoint, suite, device
OPENPI_SERVER = """
import sys
from openpi_client import base_policy
from openpi_server import WebsocketPolicyServer
from team_vla.families import PolicySpec, build_policy

port, source, suite, device = sys.argv[1:5]
spec = PolicySpec(suite=suite, method="none", device=device,
                  **({"checkpoint": source} if "/" in source else {"random_model": source}))
policy = build_policy(spec)

class Plain(base_policy.BasePolicy):
    def infer(self, obs):
        frames = [obs["observation/image"], obs["observation/wrist_image"]]
        return {"actions": policy.model.predict_action(frames, obs["prompt"], obs["observation/state"], rotate=False)}

WebsocketPolicyServer(Plain(), host="127.0.0.1", port=int(port), metadata={"model": policy.info.model_id}).serve_forever()
"""


def _has_openpi_server() -> bool:
    import importlib.util

    return importlib.util.find_spec("openpi_server") is not None


class OpenpiServerProcess:
    """openpi's own server in a child process, with ``ServerProcess``'s ``url`` / ``terminate``."""

    def __init__(self, source: str, suite: str, device: str) -> None:
        import socket
        import subprocess
        import urllib.request

        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        self.proc = subprocess.Popen([sys.executable, "-c", OPENPI_SERVER, str(port), source, suite, device],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.url = f"ws://127.0.0.1:{port}"
        deadline = time.monotonic() + 180
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5):
                    return
            except OSError:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    self.proc.kill()
                    raise RuntimeError(f"openpi's server did not start: {self.proc.stderr.read()[-2000:]}")
                time.sleep(0.3)

    def terminate(self) -> int:
        """SIGTERM (openpi's server has no graceful stop: killed by the signal is its normal end)."""
        import signal

        self.proc.terminate()
        code = self.proc.wait(60)
        return 0 if code == -signal.SIGTERM else code


class OpenpiConnection:
    """One websocket connection speaking the openpi protocol (our codec, the websockets library)."""

    def __init__(self, url: str, timeout_s: float) -> None:
        from websockets.sync.client import connect

        from team_vla.serve.msgpack_wire import unpack

        self.timeout_s = timeout_s
        self.conn = connect(url, compression=None, max_size=None, open_timeout=60).__enter__()
        self.metadata = unpack(self.conn.recv(timeout=60), 2**26)
        self.last_stats: dict[str, Any] = {}

    def infer(self, obs: dict[str, Any]) -> np.ndarray:
        from team_vla.serve.msgpack_wire import pack, unpack

        self.conn.send(pack(obs))
        reply = self.conn.recv(timeout=self.timeout_s)
        if isinstance(reply, str):
            raise RuntimeError(reply)
        answer = unpack(reply, 2**26)
        self.last_stats = answer.get("team_vla", {})
        return np.asarray(answer["actions"])

    def close(self) -> None:
        self.conn.close()


def run_setting_openpi(args: argparse.Namespace, setting: tuple[str, str, int, int], deadline: float,
                       observations: dict[tuple[int, int], dict[str, Any]]) -> dict[str, Any]:
    """``run_setting`` over the openpi protocol: one connection (episode) per client."""
    name, method, max_batch, workers = setting
    model = ["--checkpoint", args.checkpoint] if args.checkpoint else ["--random-model", args.random_model]
    extra = ["--dtype", args.dtype] if args.dtype else []
    if name == "openpi-server":
        server: Any = OpenpiServerProcess(args.checkpoint or args.random_model, args.suite, args.device)
    else:
        server = ServerProcess(
            *model, "--method", method, "--suite", args.suite, "--device", args.device, *extra,
            "--max-batch", str(max_batch), "--max-wait-ms", str(args.max_wait_ms), "--workers", str(workers),
            "--max-queue", str(max(64, args.clients * 2)),
        )
    answers: dict[tuple[int, int], np.ndarray] = {}
    batch_of: dict[tuple[int, int], int] = {}
    latencies: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()
    wall = 0.0
    try:
        warm = OpenpiConnection(server.url, args.timeout_s)
        for _ in range(2):
            warm.infer(openpi_observation(-1, 0, args.image_size))
        warm.close()
        start = threading.Barrier(args.clients + 1)

        def robot(c: int) -> None:
            conn = OpenpiConnection(server.url, args.timeout_s)
            start.wait()
            try:
                for r in range(args.requests):
                    if time.monotonic() > deadline:
                        with lock:
                            errors.append(f"client {c}: deadline reached before request {r}")
                        return
                    t0 = time.perf_counter()
                    try:
                        chunk = conn.infer(observations[(c, r)])
                    except Exception as e:  # noqa: BLE001 - counted and reported
                        with lock:
                            errors.append(f"client {c} request {r}: {e}")
                        return
                    ms = (time.perf_counter() - t0) * 1e3
                    with lock:
                        answers[(c, r)] = chunk
                        latencies.append(ms)
                        batch_of[(c, r)] = int(conn.last_stats.get("batch_size", 1))  # openpi's: one at a time
            finally:
                conn.close()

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
        "setting": name, "method": method, "workers": workers, "max_batch": max_batch, "requests": len(latencies),
        "errors": errors, "server_exit": code, "wall_s": wall,
        "throughput_rps": len(latencies) / wall if wall > 0 else 0.0,
        "latency_ms": {"p50": float(np.percentile(lat, 50)) if lat.size else None,
                       "p99": float(np.percentile(lat, 99)) if lat.size else None,
                       "mean": float(lat.mean()) if lat.size else None},
        "mean_batch": float(np.mean(list(batch_of.values()))) if batch_of else None,
        "_answers": answers, "_batch_of": batch_of,
    }


def check_openpi(args: argparse.Namespace, runs: list[dict[str, Any]],
                 observations: dict[tuple[int, int], dict[str, Any]], method: str, policy: Any) -> float:
    """Answers of a forward of one equal the episode's local seed-0 stream bit for bit (raises
    otherwise); returns the largest |served - local| over the batched answers."""
    import torch

    worst = 0.0
    mine = [s for s in runs if s["method"] == method]
    for c in range(args.clients):
        policy.reset()
        gen = torch.Generator().manual_seed(0)
        for r in range(args.requests):
            o = observations[(c, r)]
            local = policy.model.predict_action([o["observation/image"], o["observation/wrist_image"]], o["prompt"],
                                                o["observation/state"], rotate=False, generator=gen)
            for s in mine:
                got = s["_answers"].get((c, r))
                if got is None:
                    raise SystemExit(f"{s['setting']}: no answer for client {c} request {r}")
                if s["setting"] == "openpi-server":  # its noise comes from its process's RNG: not compared
                    continue
                if s["_batch_of"][(c, r)] == 1 and not np.array_equal(got, local):
                    raise SystemExit(f"{s['setting']} client {c} request {r}: a forward of one differs from the "
                                     f"local call by {np.abs(got - local).max():.3g}")
                if s["_batch_of"][(c, r)] > 1:
                    worst = max(worst, float(np.abs(got - local).max()))
    return worst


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
    model.add_argument("--random-model", default=None, help="default: tiny (json), pi05-tiny (openpi)")
    parser.add_argument("--protocol", choices=("json", "openpi"), default="json",
                        help="json: POST /act (OFT); openpi: the openpi websocket protocol (pi0 / pi0.5)")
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
    if args.random_model is None and args.checkpoint is None:
        args.random_model = "pi05-tiny" if args.protocol == "openpi" else "tiny"
    openpi = args.protocol == "openpi"
    if not (1 <= args.clients <= 64 and 1 <= args.requests <= 1000 and 1 <= args.rounds <= 20):
        raise SystemExit("--clients must be 1..64, --requests 1..1000, --rounds 1..20")
    deadline = time.monotonic() + args.deadline_s
    plan = settings(args)
    make = openpi_observation if openpi else observation
    observations = {(c, r): make(c, r, args.image_size) for c in range(args.clients) for r in range(args.requests)}
    load_before = os.getloadavg()
    # settings alternate within each round, so a noisy minute hits all of them
    run = run_setting_openpi if openpi else run_setting
    runs = [run(args, s, deadline, observations) for _ in range(args.rounds) for s in plan]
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
            worst[method] = pool.submit(check_openpi if openpi else check, args, runs, observations, method,
                                        policy).result()
        split = None if openpi else pool.submit(in_process_split, args, policy).result()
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
        print(f"{name} vs {plan[0][0]} (within-round ratios, median [min..max] over rounds): throughput "
              f"x{np.median(tput):.2f} [{min(tput):.2f}..{max(tput):.2f}], p50 latency x{np.median(p50):.2f}")
    if split is not None:
        print(f"in process on one worker thread, no HTTP (medians of 3): 8 single predict_action calls {split['singles_ms']:.0f} ms, one batch "
              f"of 8 {split['batch_ms']:.0f} ms (x{split['singles_ms'] / split['batch_ms']:.2f}); of which the "
              f"processor (image pipeline + tokenizer, per frame) {split['processor_ms']:.0f} ms for 8")
    if openpi:
        print(f"openpi protocol: every answer of a forward of one equal to the local predict_action (the episode's "
              f"seed-0 noise) bit for bit; batched answers differ by at most "
              f"{', '.join(f'{m} {w:.2e}' for m, w in worst.items())} (float32 rounding of another batch width, "
              "amplified by the random-weight flow)")
    else:
        print(f"all {total * len(runs)} answers matched their own request's direct predict_action call on the raw frames "
              f"(largest |difference| {', '.join(f'{m} {w:.2e}' for m, w in worst.items())})")
    write_json(args.json, {
        "benchmark": "serve_load" + ("_openpi" if openpi else ""),
        "args": {k: v for k, v in vars(args).items()},
        "settings": [dict(zip(("name", "method", "max_batch", "workers"), s)) for s in plan],
        "runs": [{k: v for k, v in s.items() if not k.startswith("_")} for s in runs],
        "protocol": args.protocol,
        "ratios_vs_official": ratios,
        "baseline": plan[0][0],
        "max_abs_diff_vs_direct": worst,
        "in_process_split_ms": split,
        "load_average_1min": {"before": load_before[0], "after": load_after[0]},
        "environment": environment(),
    })


if __name__ == "__main__":
    sys.exit(main())
