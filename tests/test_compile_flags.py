"""``--compile [MODE]`` on ``eval``, ``serve`` and ``bench``: parsing, refusals and where the
mode goes (the model id, hence an eval's run key; a server's ``/info``). The compiled
forward itself is tested in test_compile.py; a compiled server against an eager one in
test_serve_compiled.py."""

from __future__ import annotations

from typing import Any

import pytest

from team_vla import cli
from team_vla.cli.common import COMPILE_MODES

COMMANDS = {
    "eval": ["eval", "--suite", "libero_spatial", "--random-model", "tiny"],
    "serve": ["serve", "--random-model", "tiny"],
    "bench": ["bench", "--config", "tiny", "--out", "unused"],
}


@pytest.mark.parametrize("command", list(COMMANDS))
def test_compile_is_absent_bare_or_one_of_the_modes(command: str) -> None:
    parser = cli.build_parser()
    argv = COMMANDS[command]
    assert parser.parse_args(argv).compile is None  # absent: eager
    assert parser.parse_args([*argv, "--compile"]).compile == "default"
    for mode in COMPILE_MODES:
        assert parser.parse_args([*argv, "--compile", mode]).compile == mode


@pytest.mark.parametrize("command", list(COMMANDS))
def test_a_bad_mode_is_an_argparse_error_listing_the_allowed_ones(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        cli.main([*COMMANDS[command], "--compile", "fast"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "argument --compile: invalid choice: 'fast'" in err
    assert all(f"'{mode}'" in err for mode in COMPILE_MODES), err


def test_the_cli_modes_are_the_apis() -> None:
    from team_vla.graphs.graphs import MODES

    assert COMPILE_MODES == MODES


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["eval", "--suite", "libero_spatial", "--server", "http://127.0.0.1:9", "--compile"],
         "--compile does not apply with --server: start the server with 'team-vla serve --compile default'"),
        (["bench", "--config", "tiny", "--queries", "3", "--out", "unused"], "--queries applies with --compile"),
        (["bench", "--config", "tiny", "--frames", "q.npz", "--out", "unused"], "--frames applies with --compile"),
        (["bench", "--config", "tiny", "--no-ladder-warmup", "--out", "unused"], "--no-ladder-warmup applies with --compile"),
        (["bench", "--config", "tiny", "--buckets", "64,128", "--out", "unused"], "--buckets applies with --compile"),
        (["bench", "--config", "tiny", "--compile", "--buckets", "128,64", "--out", "unused"],
         "--buckets '128,64': expected increasing positive integers"),
        (["serve", "--random-model", "tiny", "--buckets", "64"], "--buckets applies with --compile"),
        (["serve", "--random-model", "tiny", "--compile", "--buckets", "64,x"], "--buckets '64,x': expected increasing"),
        (["eval", "--suite", "libero_spatial", "--random-model", "tiny", "--buckets", "64"], "--buckets applies with --compile"),
        (["eval", "--suite", "libero_spatial", "--random-model", "tiny", "--compile", "--buckets", "0,64"],
         "--buckets '0,64'"),
        (["bench", "--model", "openvla", "--compile", "--out", "unused"], "--compile applies to --model oft"),
        (["bench", "--config", "tiny", "--compile", "--queries", "0", "--out", "unused"], "--queries 0: expected 1..200"),
        (["bench", "--config", "tiny", "--compile", "--methods", "team,nope", "--out", "unused"], "unknown method 'nope'"),
    ],
)
def test_compile_refusals_name_the_flag(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str],
                                        monkeypatch: pytest.MonkeyPatch, tmp_path: Any) -> None:
    monkeypatch.delenv("TEAM_VLA_DEBUG", raising=False)
    monkeypatch.chdir(tmp_path)
    code = cli.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("team-vla: error: ") and needle in err[0], err
    assert not (tmp_path / "unused").exists()  # refused before anything was built or written


def test_the_mode_joins_the_model_id_so_compiled_and_eager_episodes_never_share_a_run(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """build_policy hands the model to compile_and_warm_up with the method attached; the mode
    is in the model id (the run key, the server's /info) and the warm-up report on the policy."""
    from team_vla.eval.runner import EvalPlan, run_spec_for
    from team_vla.families import PolicySpec, build as policy_module
    from team_vla.serve.engine import Engine
    from team_vla.serve.server import ServeOptions, server_info

    seen: list[tuple[Any, str | None, Any]] = []

    def fake(model: Any, mode: str | None, say: Any = None, buckets: Any = None) -> dict[str, Any] | None:
        seen.append((model.compressor.name, mode, say, buckets))
        return None if mode is None else {"mode": mode, "graphs": 3, "seconds": 1.5, "widths": [64], "buckets": [64],
                                          "total_s": 2.0}

    monkeypatch.setattr(policy_module, "compile_and_warm_up", fake)
    eager = policy_module.build_policy(PolicySpec(suite="libero_spatial", random_model="tiny", method="uniform"))
    model = eager.model
    say = print
    compiled = policy_module.build_policy(PolicySpec(suite="libero_spatial", random_model="tiny", method="uniform",
                                                     compile="max-autotune", buckets=(64, 640)), progress=say)
    assert [s[:2] for s in seen] == [("uniform", None), ("uniform", "max-autotune")] and seen[1][2:] == (say, (64, 640))
    assert eager.info.compile is None and eager.warmup is None and "[compile" not in eager.info.model_id
    assert compiled.info.compile == "max-autotune" and compiled.info.model_id == eager.info.model_id + "[compile=max-autotune]"
    assert compiled.warmup is not None and compiled.warmup["graphs"] == 3
    plan = EvalPlan("libero_spatial", (0,), 1)
    assert run_spec_for(plan, eager.info, {}).key != run_spec_for(plan, compiled.info, {}).key

    info = server_info(compiled, Engine(compiled.model, compiled.unnorm_key), ServeOptions())
    assert info["compile"] == "max-autotune" and info["model_id"].endswith("[compile=max-autotune]")
    assert info["compile_warmup"] == {"graphs": 3, "seconds": 1.5, "widths": [64], "buckets": [64], "total_s": 2.0}
    plain = server_info(eager, Engine(model, eager.unnorm_key), ServeOptions())
    assert plain["compile"] is None and plain["compile_warmup"] is None


def test_serve_and_eval_pass_the_mode_on(monkeypatch: pytest.MonkeyPatch) -> None:
    from team_vla.cli.eval_ray import policy_factory
    from team_vla.cli.serve_command import validate_serve_args

    parser = cli.build_parser()
    spec, _ = validate_serve_args(parser.parse_args(["serve", "--random-model", "tiny", "--compile", "reduce-overhead",
                                                     "--buckets", "64,256,640"]))
    assert spec.compile == "reduce-overhead" and spec.buckets == (64, 256, 640)
    assert validate_serve_args(parser.parse_args(["serve", "--random-model", "tiny"]))[0].compile is None
    args = parser.parse_args(["eval", "--suite", "libero_spatial", "--random-model", "tiny", "--compile", "--buckets",
                              "128,640", "--ray"])
    cli.validate_eval_args(args)
    factory = policy_factory(args, "libero_spatial")  # what each Ray actor builds
    assert factory.args[0].compile == "default" and factory.args[0].buckets == (128, 640)
