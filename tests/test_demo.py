"""clarify demo: every option is checked before a dataset is generated (one line, exit 2, nothing written)."""

import pytest

from clarify import demo
from clarify.cli import main


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--skip-rate", "-1"], "--skip-rate must be a finite number >= 0, got -1.0"),
        (["--skip-rate", "nan"], "--skip-rate must be a finite number >= 0, got nan"),
        (["--methods", "mr,mr"], "--methods: mr given more than once"),
        (["--tasks", "dial-turn,dial-turn"], "--tasks: dial-turn given more than once"),
        (["--methods", "mr,"], "--methods: empty name in 'mr,'"),
        (["--methods", "mr,nope"], "unknown method 'nope'"),
        (["--tasks", "walker-walk"],
         "--tasks walker-walk: the demo generates scripted data, which covers Metaworld tasks only; for walker-walk, "
         "make SAC data with `clarify data generate walker-walk --source sac --out FILE` and run `clarify train`"),
        (["--seeds", "0"], "--seeds must be >= 1, got 0"),
    ],
)
def test_a_bad_demo_option_is_refused_before_any_dataset(tmp_path, monkeypatch, capsys, options, message):
    def no_generation(*args, **kwargs):
        raise AssertionError("a dataset was generated before the options were checked")

    monkeypatch.setattr(demo, "ensure_dataset", no_generation)
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), *options]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"clarify: error: {message}") and err.count("\n") == 1
    assert not out.exists()
