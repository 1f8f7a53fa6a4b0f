"""Every recipe script answers bad input with one line on stderr and exit status 2."""

import pytest

from conftest import load


@pytest.mark.parametrize(
    ("script", "args", "message"),
    [
        ("evaluate", ["does/not/exist"], "does/not/exist has no record.json"),
        ("evaluate", ["idm", "--bank-seed", "-1"], "--bank-seed must be >= 0"),
        ("evaluate", ["idm", "--num-scenarios", "0"], "--num-scenarios must be in [1, 100]"),
        ("evaluate", ["idm", "--reaction-steps", "0"], "--reaction-steps must be >= 1"),
        ("evaluate", ["idm", "--bogus"], "unrecognized arguments: --bogus"),
        ("plot", ["nowhere"], "nowhere has no record.json"),
        ("study/report", ["--study", "nowhere"], "no study folder at nowhere"),
        ("study/train", ["--variants", "robust"], "--variants must be among"),
        ("study/train", ["--seeds", "-1"], "--seeds must be >= 0"),
        ("study/train", ["--profile", "fast"], "--profile must be one of ['driver']"),
        ("study/train", ["loss.epsilon=1"], "unknown config key 'loss.epsilon'"),
        ("summarize", ["nowhere"], "no record.json in nowhere"),
        (
            "study/train_adversary",
            [
                "results/study/cat_seed0",
                "--warm-start",
                "best-push",
                "--parametrisation",
                "perturbation",
            ],
            "--warm-start needs --parametrisation direction",
        ),
        (
            "study/train_adversary",
            ["results/study/actor_seed2", "--warm-start", "best-push"],
            "actor_seed2/audit.json has no pushes",
        ),
        ("study/measure", ["nowhere"], "nowhere has no"),
        ("sweep_local", ["--sweep", "nowhere.yaml"], "no sweep file at nowhere.yaml"),
        ("sweep_local", ["threads=0"], "threads must be null or an int >= 1"),
    ],
)
def test_bad_input_is_one_line_and_exit_status_2(capsys, script, args, message):
    with pytest.raises(SystemExit) as exit_:
        load(script).main(args)
    assert exit_.value.code == 2
    captured = capsys.readouterr()
    assert captured.err.startswith("error: ") and captured.err.count("\n") == 1, captured.err
    assert message in captured.err and "usage:" not in captured.err


def test_help_still_shows_the_usage(capsys):
    with pytest.raises(SystemExit) as exit_:
        load("evaluate").main(["--help"])
    assert exit_.value.code == 0 and "usage:" in capsys.readouterr().out
