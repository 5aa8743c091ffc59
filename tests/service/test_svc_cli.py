"""``basil train`` refuses options its agent cannot honour before any training starts."""

from typer.testing import CliRunner

from service.cli import app as cli


def test_train_refuses_decay_for_rl2():
    result = CliRunner().invoke(cli, ["train", "--agent", "rl2", "--decay", "--steps", "1"])
    assert result.exit_code == 2 and "constant rate" in result.output


def test_train_refuses_an_unknown_agent():
    result = CliRunner().invoke(cli, ["train", "--agent", "nope", "--steps", "1"])
    assert result.exit_code == 2 and "must be one of" in result.output
