"""Bad input to ``team-vla``: one clear line on stderr, a non-zero exit, never a traceback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from team_vla import cli


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """The real entry point in a fresh interpreter (about 3 s each: torch is imported)."""
    env = {k: v for k, v in os.environ.items() if k != "TEAM_VLA_DEBUG"}
    return subprocess.run(
        [sys.executable, "-m", "team_vla.cli", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120
    )


def _check_line(code: int, stderr: str, *needles: str) -> None:
    assert code == 2, (code, stderr)
    assert "Traceback" not in stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    assert lines[0].startswith("team-vla: error: ")
    for n in needles:
        assert n in lines[0], lines[0]


def _assert_clean_error(proc: subprocess.CompletedProcess[str], *needles: str) -> None:
    assert "Traceback" not in proc.stdout
    _check_line(proc.returncode, proc.stderr, *needles)


def _main(argv: list[str], capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> tuple[int, str]:
    """``cli.main`` in this process: returns (exit status, stderr); no exception may escape."""
    monkeypatch.delenv("TEAM_VLA_DEBUG", raising=False)
    capsys.readouterr()
    code = cli.main(argv)
    return code, capsys.readouterr().err


EVAL = ["eval", "--random-model", "tiny", "--trials", "1", "--max-steps", "2"]


@pytest.mark.parametrize(
    "extra, needles",
    [
        (["--suite", "libero_91"], ["--suite 'libero_91'", "libero_spatial, libero_object, libero_goal, libero_10"]),
        (["--suite", "libero_goal", "--tasks", "0,10"], ["task id 10 is out of range", "0..9"]),
        (["--suite", "libero_goal", "--tasks", "zero"], ["--tasks", "'0,3'"]),
        (["--suite", "libero_goal", "--shard", "2"], ["--shard '2'", "i/n"]),
        (["--suite", "libero_goal", "--shard", "4/4"], ["0 <= i < n"]),
        (["--suite", "libero_goal", "--trials", "51"], ["--trials 51", "1..50"]),
        (["--suite", "libero_goal", "--max-steps", "301"], ["--max-steps 301", "1..300"]),
        (["--suite", "libero_goal", "--method", "fastvv"], ["--method 'fastvv'", "team, none, random, uniform, fastv"]),
        (["--suite", "libero_goal", "--method", "fastv", "--option", "kep=3"], ["--option", "'kep'", "keep"]),
        (["--suite", "libero_goal", "--method", "tome", "--option", "r=-2"], ["--option", "r must be an integer >= 0"]),
        (["--suite", "libero_goal", "--method", "fastv", "--option", "keep"], ["--option 'keep'", "KEY=VALUE"]),
        (["--suite", "libero_goal", "--method", "none", "--preset", "libero_goal"], ["--preset only applies"]),
        (["--suite", "libero_goal", "--preset", "libero_91"], ["--preset 'libero_91'"]),
        (["--suite", "libero_goal", "--video-all"], ["--video-all needs --video-dir"]),
        (["--suite", "libero_goal", "--device", "gpu"], ["--device 'gpu'"]),
    ],
)
def test_eval_rejects_bad_arguments(
    tmp_path: Path, extra: list[str], needles: list[str], capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    code, err = _main([*EVAL, "--db", str(tmp_path / "r.sqlite"), *extra], capsys, monkeypatch)
    _check_line(code, err, *needles)
    assert not (tmp_path / "r.sqlite").exists()  # nothing written for a rejected command


@pytest.mark.parametrize("case", ["unknown-suite", "missing-checkpoint", "unwritable-db"])
def test_the_real_entry_point_fails_cleanly(tmp_path: Path, case: str) -> None:
    """Through ``python -m team_vla.cli`` in a subprocess: argument, folder and database checks
    (every error is also checked in-process above and below, which is 10x faster)."""
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    db = str(tmp_path / "r.sqlite")
    argv, needles = {
        "unknown-suite": ([*EVAL, "--suite", "libero_91", "--db", db], ["unknown suite"]),
        "missing-checkpoint": (
            ["eval", "--suite", "libero_spatial", "--checkpoint", str(tmp_path / "nope"), "--db", db],
            ["--checkpoint", "folder not found"],
        ),
        "unwritable-db": ([*EVAL, "--suite", "libero_spatial", "--db", str(blocker / "r.sqlite")], ["--db", "a-file"]),
    }[case]
    _assert_clean_error(_run(*argv, cwd=tmp_path), *needles)


def test_eval_rejects_a_missing_checkpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    missing = tmp_path / "no-such-checkpoint"
    code, err = _main(["eval", "--suite", "libero_spatial", "--checkpoint", str(missing), "--db",
                       str(tmp_path / "r.sqlite")], capsys, monkeypatch)
    _check_line(code, err, "--checkpoint", str(missing), "folder not found")
    (tmp_path / "weights.bin").write_bytes(b"")
    code, err = _main(["eval", "--suite", "libero_spatial", "--checkpoint", str(tmp_path / "weights.bin")],
                      capsys, monkeypatch)
    _check_line(code, err, "not a folder")


def test_eval_rejects_an_unwritable_db(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    code, err = _main([*EVAL, "--suite", "libero_spatial", "--db", str(blocker / "r.sqlite")], capsys, monkeypatch)
    _check_line(code, err, "--db", str(blocker / "r.sqlite"))
    code, err = _main([*EVAL, "--suite", "libero_spatial", "--db", str(tmp_path)], capsys, monkeypatch)
    _check_line(code, err, "is a directory")


def test_model_is_required(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:  # argparse's own usage error
        cli.main(["eval", "--suite", "libero_spatial"])
    assert exc.value.code == 2
    assert "one of the arguments --checkpoint --random-model --server is required" in capsys.readouterr().err


def test_report_rejects_a_missing_or_foreign_db(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    code, err = _main(["report", "--db", str(tmp_path / "none.sqlite")], capsys, monkeypatch)
    _check_line(code, err, "results database not found")
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"garbage" * 200)
    code, err = _main(["report", "--db", str(junk)], capsys, monkeypatch)
    _check_line(code, err, "not a team-vla results database")


@pytest.mark.parametrize(
    "text, expected", [("all", tuple(range(10))), ("3", (3,)), ("0,3", (0, 3)), ("7,2-4,2", (2, 3, 4, 7))]
)
def test_parse_tasks(text: str, expected: tuple[int, ...]) -> None:
    assert cli.parse_tasks(text, 10) == expected


def test_parse_shard() -> None:
    assert cli.parse_shard("0/1") == (0, 1) and cli.parse_shard(" 3 / 4 ") == (3, 4)
    for bad in ("1", "a/b", "-1/2", "1/0", "2/2", "1/2/3"):
        with pytest.raises(cli.CliError, match="--shard"):
            cli.parse_shard(bad)


def test_extra_subcommands_can_be_registered() -> None:
    def register(sub: object) -> None:
        p = sub.add_parser("hello")  # type: ignore[attr-defined]
        p.set_defaults(func=lambda args: 0)

    cli.EXTRA_SUBCOMMANDS.append(register)
    try:
        assert cli.main(["hello"]) == 0
    finally:
        cli.EXTRA_SUBCOMMANDS.remove(register)


def test_video_needs_imageio_and_a_writable_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    argv = [*EVAL, "--suite", "libero_spatial", "--db", str(tmp_path / "r.sqlite")]
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    code, err = _main([*argv, "--video-dir", str(blocker)], capsys, monkeypatch)
    _check_line(code, err, "--video-dir", "not a writable folder")
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # as if the extra were not installed
    code, err = _main([*argv, "--video-dir", str(tmp_path / "v")], capsys, monkeypatch)
    _check_line(code, err, "--video-dir needs imageio", "team-vla[video]")
    assert not (tmp_path / "r.sqlite").exists()


def test_every_subcommand_help_renders(capsys: pytest.CaptureFixture[str]) -> None:
    """argparse formats help strings with %: an unescaped '%' breaks `--help` (it did for bench)."""
    parser = cli.build_parser()
    top = parser.format_help()
    assert "{'option_strings'" not in top
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    assert {"eval", "report", "quickstart", "serve", "viz", "ablate", "bench"} <= set(sub.choices)
    for name, p in sub.choices.items():
        text = p.format_help()
        assert name in text and "usage:" in text
