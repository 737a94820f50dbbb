"""Configuration: presets, TOML round trip, CLI overrides and clear errors."""

import dataclasses
import inspect

import pytest

from bher.app.cli import TrainArgs
from bher.common.config.flags import parse
from bher.common.config.presets import DEFAULT_PRESET, PRESETS
from bher.common.config.settings import (
    AgentConfig,
    ConfigError,
    ReplayConfig,
    TrainConfig,
    build_config,
    load_toml,
    save_toml,
)
from bher.common.envs.registry import ENVS, PAPER_ENVS


def _preset_values(preset: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for key, value in preset.items():
        if isinstance(value, dict):
            out.update(_preset_values(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def _value(cfg: TrainConfig, path: str) -> object:
    for part in path.split("."):
        cfg = getattr(cfg, part)
    return cfg


def test_each_environment_trains_with_its_preset() -> None:
    """A run takes its environment's preset, found by the registry name or any alias, over
    the defaults; an environment without one takes DEFAULT_PRESET; the variant and the
    command line still win over it."""
    for name, entry in ENVS.items():
        preset = _preset_values(PRESETS.get(name, DEFAULT_PRESET))
        for spelled in (name, *entry.aliases):
            cfg = build_config(spelled)
            assert {k: _value(cfg, k) for k in preset} == preset, spelled
    gym_id = build_config("FetchPush-v4")  # any gymnasium goal env: no preset of its own
    default = _preset_values(DEFAULT_PRESET)
    assert {k: _value(gym_id, k) for k in default} == default
    assert all(PRESETS[e] is not DEFAULT_PRESET for e in PAPER_ENVS)  # each its own
    over = build_config("HandReach", overrides={"n_batches": 3, "replay": {"temperature": 2}})
    assert (over.n_batches, over.replay.temperature) == (3, 2.0)
    assert over.n_cycles == PRESETS["HandReach"]["n_cycles"]  # the rest of the preset stays
    her = build_config("HandReach", overrides={"variant": "her"})
    assert her.agent.heads == 1 and her.batch_size == PRESETS["HandReach"]["batch_size"]


def test_every_field_has_its_docstring_in_the_help(capsys) -> None:
    """tyro shows each field's docstring as its --help text: every field has one, and it
    reads as one paragraph (the first words and the last words of it are in the help)."""
    import docstring_parser

    with pytest.raises(SystemExit):
        parse(TrainArgs, ["--help"], "bher train", "")
    shown = " ".join(capsys.readouterr().out.replace("│", " ").split())
    for cls in (TrainConfig, AgentConfig, ReplayConfig):
        docs = {p.arg_name: p.description for p in docstring_parser.parse_from_object(cls).params}
        for f in dataclasses.fields(cls):
            doc = " ".join(inspect.cleandoc(docs.get(f.name) or "").split())
            assert doc, (cls.__name__, f.name)
            if not dataclasses.is_dataclass(f.type if isinstance(f.type, type) else None):
                words = doc.split()
                assert " ".join(words[:4]) in shown and " ".join(words[-3:]) in shown, f.name


def test_help_flows_a_docstring_over_its_source_lines(capsys, monkeypatch) -> None:
    """A field docstring's indented continuation lines flow on in one paragraph, not a line
    break each (what flags.py's `_flowing` is for): on a terminal wide enough, each is one
    line of --help. tyro breaks before a line that starts with no letter: those are left out."""
    import docstring_parser

    monkeypatch.setenv("COLUMNS", "1000")
    with pytest.raises(SystemExit):
        parse(TrainArgs, ["--help"], "bher train", "")
    lines = [" ".join(line.replace("│", " ").split())
             for line in capsys.readouterr().out.splitlines()]
    checked = 0
    for cls in (TrainConfig, AgentConfig, ReplayConfig):
        docs = {p.arg_name: p.description for p in docstring_parser.parse_from_object(cls).params}
        for f in dataclasses.fields(cls):
            doc = inspect.cleandoc(docs.get(f.name) or "")
            rest = doc.splitlines()[1:]
            if rest and all(line[:1].isalpha() for line in rest):
                flowed = " ".join(doc.split())
                assert any(flowed in line for line in lines), (cls.__name__, f.name)
                checked += 1
    assert checked >= 5


def test_toml_file_then_cli_override(tmp_path) -> None:
    f = tmp_path / "c.toml"
    f.write_text('env = "FetchReach"\nepochs = 3\n[agent]\nheads = 4\n[replay]\ntemperature = 5\n')
    cfg = parse(TrainArgs, ["--config", str(f), "--heads", "2", "--replay.priority", "uniform"],
                "bher train", "").cfg
    assert (cfg.env, cfg.epochs, cfg.agent.heads) == ("FetchReach", 3, 2)
    assert cfg.replay.temperature == 5.0 and cfg.replay.priority == "uniform"
    assert cfg.n_cycles == 5  # from the FetchReach preset
    save_toml(cfg, tmp_path / "out.toml", {"versions": {"torch": "x"}})
    assert load_toml(tmp_path / "out.toml") == cfg


@pytest.mark.parametrize("overrides, match", [
    ({"agent": {"heads": 0}}, "heads"),
    ({"replay": {"priority": "lowest"}}, "low-variance"),
    ({"epochs": "many"}, "epochs"),
    ({"bogus": 1}, "unknown option 'bogus'"),
    ({"agent": {"polyak": 2.0}}, "polyak"),
    ({"env": "NoSuchEnv-v0", "epochs": 1}, None),
])
def test_bad_options_fail_clearly(overrides, match) -> None:
    if match is None:
        from bher.common.envs.registry import make_env

        build_config(overrides=overrides)  # names are checked when the env is made
        with pytest.raises(ValueError, match="Point2DLargeEnv"):
            make_env(overrides["env"])
        return
    with pytest.raises(ConfigError, match=match):
        build_config("Point2DLargeEnv", overrides=overrides)
