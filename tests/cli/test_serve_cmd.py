"""``lbcb-om serve`` refuses wrong arguments before it starts anything."""

from __future__ import annotations

import pytest

from backend.cli import main


@pytest.mark.parametrize("argv, message", [
    (["--port", "99999"], "99999 is not a port number (1-65535)"),
    (["--port", "0"], "0 is not a port number"),
    (["--gateway-port", "x"], "'x' is not a port number"),
    (["--viser-port", "-1"], "-1 is not a port number"),
    (["--clock", "sundial"], "invalid choice"),
])
def test_wrong_arguments_are_a_usage_error(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as exit_info:
        main(["serve", "--data-dir", str(tmp_path / "data"), *argv])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "data").exists()          # nothing was created
