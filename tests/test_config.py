from dataclasses import dataclass, field

import pytest

from momo_rl.config import ConfigError, from_dict, load_config, split_argv, to_dict


@dataclass
class Inner:
    width: int = 64


@dataclass
class Cfg:
    lr: float = 3e-4
    name: str = "momo"
    inner: Inner = field(default_factory=Inner)


def test_overrides_and_files(tmp_path):
    f = tmp_path / "a.yaml"
    f.write_text("lr: 0.1\ninner:\n  width: 8\n")
    cfg = load_config(Cfg, [f], ["inner.width=16"])
    assert cfg.lr == 0.1 and cfg.inner.width == 16 and cfg.name == "momo"
    assert from_dict(Cfg, to_dict(cfg)) == cfg


def test_bad_input_is_named():
    with pytest.raises(ConfigError, match="nope"):
        load_config(Cfg, [], ["nope=1"])
    with pytest.raises(ConfigError, match="lr"):
        load_config(Cfg, [], ["lr=fast"])
    with pytest.raises(ConfigError, match="not found"):
        load_config(Cfg, ["/does/not/exist.yaml"])
    with pytest.raises(ConfigError):
        split_argv(["--bogus"])


def test_help_lists_every_key_and_exits_cleanly(capsys):
    from momo_rl.config import parse_config

    with pytest.raises(SystemExit) as exit_info:
        parse_config(Cfg, ["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "lr: 0.0003" in out and "width: 64" in out and "--config FILE" in out
