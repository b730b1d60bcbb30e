"""Consecutive-query mode of the methods benchmark: the temporal methods (VLA-Cache,
SpecPrune-VLA) on the frames of a real LIBERO episode, against the full model.

The episode: LIBERO ``libero_spatial`` task 0, initial state 0, seed 0, the protocol's reset and
10 no-ops, then a *fixed* action sequence (a slow circle in x/y with a descent and a rise,
gripper open: :func:`fixed_action`; not a policy's actions, so every configuration sees the same
frames). The raw frames, robot state and action of **every** env step are saved to ``--frames``
(npz) and reused: ``queries`` x 8 steps.

Each configuration runs the episode as the LIBERO rollout does: it queries at an env step, hands
the chunk about to be executed (the fixed actions of the next 8 steps) to its method
(``observe_actions``: SpecPrune-VLA's velocity switch, which may stop the chunk early to re-plan
on entering precise mode), executes that many steps, handing each executed step's frames to a
method that keeps a per-step buffer (``needs_step_frames``: SpecPrune-VLA's reference frame,
1-5 steps back), then queries again. So SpecPrune runs with its published defaults (per-step
reference, re-plan), and a re-plan moves its next query earlier than the full model's.

After ``--warmup`` untimed full-model forwards, each configuration keeps its own compressor
for the whole episode (reset once at its start, as the rollout does); the queries are interleaved
(query i of every configuration, then query i + 1) so machine noise hits all alike. Reported per
configuration and query: the env step it ran at, ``predict_action`` wall time, paired speed-up
full / method at the same query index (first query, and the median over the others = steady
state), FLOPs % of the full model (attention priced at the keys each layer attended to; the
methods' side softmax QK^T and TEAM's own matmuls included), the method's own timed work, the
time spent handing the step frames over (the image pipeline of every executed step; outside
``predict_action``, reported apart), and the bytes it holds between queries.
"""

from __future__ import annotations

import math
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from team_vla import TeamConfig
from team_vla.bench.harness import method_flops, team_configs
from team_vla.compress.api import make_compressor, make_options

UNNORM = "libero_spatial_no_noops"
SUITE, TASK, INIT, SEED, STRIDE = "libero_spatial", 0, 0, 0, 8
METHODS = ("vla_cache", "specprune")


def fixed_action(step: int) -> np.ndarray:
    """The env action at policy step ``step`` (env units, gripper -1 = open)."""
    phase = 2 * math.pi * step / 48
    z = -0.3 if step < 40 else 0.3
    return np.array([0.5 * math.cos(phase), 0.5 * math.sin(phase), z, 0.0, 0.0, 0.0, -1.0])


def render_steps(steps: int, path: Path, suite: str = SUITE, task_id: int = TASK) -> dict[str, Any]:
    """Render ``steps`` env steps of the fixed episode of ``suite``'s task ``task_id`` (the
    frames before each step's action) and save them to ``path``."""
    from team_vla.eval.libero_env import close_env, get_task, load_init_states, make_env, reset_env
    from team_vla.eval.protocol import NOOP_ACTION, NUM_NOOP_STEPS, policy_input

    task = get_task(suite, task_id)
    env = make_env(task)
    try:
        obs = reset_env(env, load_init_states(task)[INIT], SEED)
        for _ in range(NUM_NOOP_STEPS):
            obs, _, _, _ = env.step(list(NOOP_ACTION))
        agent, wrist, proprio, actions = [], [], [], []
        for step in range(steps):
            q = policy_input(obs)
            agent.append(q.agent_frame)
            wrist.append(q.wrist_frame)
            proprio.append(q.proprio)
            actions.append(fixed_action(step))
            obs, _, _, _ = env.step(actions[-1].tolist())
    finally:
        close_env(env)
    data = dict(agent=np.stack(agent), wrist=np.stack(wrist), proprio=np.stack(proprio), actions=np.stack(actions),
                instruction=np.array(task.language))
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **data)
    return data


def load_steps(path: Path, queries: int, suite: str = SUITE, task_id: int = TASK) -> dict[str, Any]:
    """The episode's per-step frames for ``queries`` queries (rendered if the file lacks them;
    a file of the older query-frames-only layout, actions (N, 8, 7), is rendered again)."""
    steps = queries * STRIDE
    if path.is_file():
        with np.load(path) as f:
            data = {k: f[k] for k in f.files}
        if data["actions"].ndim == 2 and len(data["agent"]) >= steps:
            return data
    return render_steps(steps, path, suite, task_id)


def _observe_step(model: Any, compressor: Any, images: list[np.ndarray]) -> float:
    """Hand one executed step's frames to the configuration's method; the wall time (ms)."""
    model.compressor = compressor
    t = time.perf_counter()
    model.observe_step(images)
    return (time.perf_counter() - t) * 1e3


def _forward(model: Any, compressor: Any, images: list[np.ndarray], instruction: str, proprio: np.ndarray) -> tuple[float, Any]:
    model.compressor = compressor  # the configuration's own instance: its episode state carries over
    device = model.device
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t = time.perf_counter()
    model.predict_action(images, instruction, proprio, unnorm_key=UNNORM)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return (time.perf_counter() - t) * 1e3, model.last_stats


def query_flops(model: Any, compressor: Any, spec: Any, stats: Any, n_instr: int) -> float:
    """The benchmarks' traced FLOPs (keys attended to, TEAM's own) plus the side softmax QK^T
    of probs-beside-SDPA methods."""
    flops = method_flops(model, spec, stats, n_instr)
    d = model.config.text.hidden_size
    if compressor.probs_beside_sdpa:
        for layer in compressor.attention_layers:
            flops += 2.0 * stats.seq_len_per_layer[layer][0] * stats.kv_len_per_layer[layer][0] * d
    return flops


def consecutive_specs(depth: int, no_team: bool, only: list[str] | None) -> dict[str, Any]:
    """The configurations, each method at its published defaults (``full`` always runs)."""
    specs: dict[str, Any] = {"full": None}
    if not no_team:
        name, team = next((k, v) for k, v in team_configs(196, 80).items() if k.startswith("paper_budget"))
        specs[f"team_{name}"] = team if depth > 16 else team.replace(merge_layer=depth // 2)
    for method in METHODS:
        specs[f"{method}_default"] = make_options(method).fit_to_depth(depth)
    # SpecPrune-VLA's dynamic stage (off in its release): per camera, cut after its layers
    specs["specprune_dynamic"] = make_options("specprune", dynamic=True).fit_to_depth(depth)
    if only:
        unknown = sorted(set(only) - set(specs))
        if unknown:
            raise ValueError(f"--only {unknown}: the consecutive mode's configurations are {list(specs)}")
        specs = {k: v for k, v in specs.items() if k == "full" or k in only}
    return specs


def run_consecutive(model: Any, args: Any, label: str) -> dict[str, Any]:
    depth = model.config.text.num_hidden_layers
    n = args.consecutive
    data = load_steps(Path(args.frames), n)
    instruction = str(data["instruction"])
    specs = consecutive_specs(depth, args.no_team, getattr(args, "only", None))
    n_instr = int(model.processor([[data["agent"][0], data["wrist"][0]]], [instruction])["instruction_mask"].sum())
    rows: dict[str, dict[str, list[Any]]] = {k: {"ms": [], "flops": [], "own_ms": [], "state_bytes": [], "visual": [],
                                                  "info": [], "env_step": [], "executed": [], "step_frames_ms": []}
                                             for k in specs}
    compressors = {k: make_compressor(v) for k, v in specs.items()}
    at = {k: 0 for k in specs}  # each configuration's env step
    for c in compressors.values():
        c.check_model(depth)
        c.reset()  # the episode starts
    for _ in range(args.warmup):  # untimed: the process's first forwards are slow (allocator, kernels)
        _forward(model, make_compressor(None), [data["agent"][0], data["wrist"][0]], instruction, data["proprio"][0])
    for i in range(n):
        for name, spec in specs.items():
            t, c = at[name], compressors[name]
            ms, st = _forward(model, c, [data["agent"][t], data["wrist"][t]], instruction, data["proprio"][t])
            execute = c.observe_actions(data["actions"][t : t + STRIDE])  # the chunk about to run
            executed = STRIDE if execute is None else max(1, int(execute))
            step_ms = 0.0
            if c.needs_step_frames:  # the executed steps without a query, as the rollout hands them
                for j in range(t + 1, t + executed):
                    step_ms += _observe_step(model, c, [data["agent"][j], data["wrist"][j]])
            at[name] = t + executed
            flops = query_flops(model, c, spec, st, n_instr)
            r = rows[name]
            r["ms"].append(ms)
            r["flops"].append(flops)
            r["own_ms"].append(sum(v for k, v in st.timings_ms.items() if k.startswith("method.") or k in ("stage1", "stage2")))
            r["state_bytes"].append(st.state_bytes[0] if st.state_bytes else 0)
            r["visual"].append([max(0, row[0] - (st.seq_len_per_layer[0][0] - st.visual_in[0])) for row in st.seq_len_per_layer])
            r["info"].append(dict(st.info))
            r["env_step"].append(t)
            r["executed"].append(executed)
            r["step_frames_ms"].append(step_ms)
        print(f"query {i + 1}/{n}: " + ", ".join(f"{k} {rows[k]['ms'][-1]:.0f} ms (step {rows[k]['env_step'][-1]})"
                                                for k in specs), flush=True)
    model.compressor = make_compressor(None)
    full = rows["full"]
    out_rows = []
    header = f"{'config':<34}{'x first':>8}{'x steady':>9}{'FLOPs % first':>14}{'FLOPs % steady':>15}{'own %':>7}{'held MiB':>9}"
    print("\n" + header)
    for name, spec in specs.items():
        r = rows[name]
        ratio = [f / m for f, m in zip(full["ms"], r["ms"])]
        frac = [100 * f / g for f, g in zip(r["flops"], full["flops"])]
        own = [100 * o / f for o, f in zip(r["own_ms"], full["ms"])]
        row = {
            "config": name,
            "method": "none" if spec is None else ("team" if isinstance(spec, TeamConfig) else name.rsplit("_", 1)[0]),
            "options": None if spec is None else spec.to_dict(),
            "predict_action_ms": r["ms"],
            "speedup_per_query": ratio,
            "speedup_first": ratio[0],
            "speedup_steady": statistics.median(ratio[1:]) if n > 1 else None,
            "flops_percent_per_query": frac,
            "flops_percent_first": frac[0],
            "flops_percent_steady": statistics.median(frac[1:]) if n > 1 else None,
            "own_ms_per_query": r["own_ms"],
            "own_percent_steady": statistics.median(own[1:]) if n > 1 else own[0],
            "state_bytes_per_query": r["state_bytes"],
            "state_bytes_max": max(r["state_bytes"]),
            "visual_tokens_per_layer_per_query": r["visual"],
            "info_per_query": r["info"],
            "env_step_per_query": r["env_step"],
            "executed_per_query": r["executed"],
            "step_frames_ms_per_query": r["step_frames_ms"],
        }
        out_rows.append(row)
        steady = row["speedup_steady"] if row["speedup_steady"] is not None else float("nan")
        fsteady = row["flops_percent_steady"] if row["flops_percent_steady"] is not None else float("nan")
        print(f"{name:<34}{row['speedup_first']:>7.2f}x{steady:>8.2f}x{row['flops_percent_first']:>13.1f}%"
              f"{fsteady:>14.1f}%{row['own_percent_steady']:>6.2f}%{row['state_bytes_max'] / 2**20:>9.1f}")
    print(f"\n{label}; {n} consecutive queries (every {STRIDE} env steps unless a method re-plans) of {SUITE} task "
          f"{TASK}, fixed actions, every executed step's frames to the methods that keep them; "
          f"{args.warmup} untimed warm-up forward(s), then one pass, "
          "queries interleaved across configurations; speed-up = full / config at the same query (first query; "
          "steady = median over queries 2..N); FLOPs include the vision towers.")
    return {"rows": out_rows, "queries": n, "warmup": args.warmup, "stride_env_steps": STRIDE, "suite": SUITE, "task": TASK,
            "init_state": INIT, "seed": SEED, "instruction": instruction, "actions": "fixed (fixed_action)",
            "step_frames": "every executed env step without a query, to methods with needs_step_frames",
            "frames_file": str(args.frames)}
