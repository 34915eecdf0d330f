"""One description of the tracker options: the config, the parameter file and every front end agree with it."""
import math
from pathlib import Path

import pytest
import yaml

from mambatrack_ros.bag.replay import build_parser as replay_parser
from mambatrack_ros.demo.demo import build_parser as demo_parser
from mambatrack_ros.demo.demo import node_parameters
from mambatrack_ros.evaluation.trackers import parse_tracker_spec
from mambatrack_ros.node.params import PARAMETERS, settings_from_values
from mambatrack_ros.tracking.options import OPTIONS, TrackerConfig, tracker_config_from

YAML = Path(__file__).resolve().parents[1] / "params" / "mambatrack.yaml"
# A value other than the default for each option, valid on its own and together.
CHANGED = {"checkpoint": "paper", "preset": "paper", "device": "cpu", "runtime": "torch", "enhance_mode": "never",
           "enhance_threshold": 0.5, "score_threshold": 0.45, "lost_frames": 7, "score_relative": 0.6,
           "template_factor": 2.5, "search_factor": 4.5, "lost_search_factor": 7.0, "min_box_size": 10.0,
           "size_rate": 0.5, "size_calibration": 0.0,
           "redetect_windows": 0, "redetect_interval": 4, "redetect_crops": 1, "redetect_threshold": 0.6,
           "redetect_confirm_frames": 2}


def _yaml_lines() -> dict[str, tuple[object, str]]:
    """name -> (value, comment) of every parameter line of the file."""
    values = yaml.safe_load(YAML.read_text())["/**"]["ros__parameters"]
    comments = {}
    for line in YAML.read_text().splitlines():
        key, sep, rest = line.strip().partition(":")
        if sep and key in values:
            comments[key] = rest.partition("#")[2]
    return {name: (value, comments[name]) for name, value in values.items()}


def test_the_table_covers_every_config_field_and_none_else() -> None:
    assert list(OPTIONS) == list(TrackerConfig.__dataclass_fields__) == list(CHANGED)
    assert TrackerConfig().to_dict() == {name: opt.default for name, opt in OPTIONS.items()}
    assert TrackerConfig(**CHANGED).to_dict() == CHANGED


def test_the_parameter_file_agrees_with_the_options() -> None:
    lines = _yaml_lines()
    assert list(lines) == list(PARAMETERS), "the file lists every parameter, in the order the node declares them"
    for name, opt in PARAMETERS.items():
        value, comment = lines[name]
        assert value == opt.default and type(value) is type(opt.default), name
        for choice in opt.choices:
            assert choice in comment, f"{name}: the comment does not name {choice!r}"
        assert opt.bounds() in comment, f"{name}: the comment does not give the range {opt.bounds()}"
    settings_from_values({name: value for name, (value, _) in lines.items()})  # and the file is valid


def test_the_node_validates_each_tracker_option_by_its_entry() -> None:
    defaults = {name: opt.default for name, opt in PARAMETERS.items()}
    assert settings_from_values({**defaults, **CHANGED}).tracker == TrackerConfig(**CHANGED)
    assert settings_from_values({**defaults, "score_threshold": 0}).tracker.score_threshold == 0.0  # YAML "0"
    for name, bad in (("lost_frames", 0), ("size_rate", 0.0), ("enhance_mode", "sometimes"), ("device", "gpu"),
                      ("min_box_size", math.inf), ("score_threshold", True), ("checkpoint", ""),
                      ("diagnostics_period", 1e-6)):  # it starved the tracker
        with pytest.raises(ValueError, match=f"parameter {name} must be .*got"):
            settings_from_values({**defaults, name: bad})
    with pytest.raises(ValueError, match="parameter lost_search_factor .* must be at least search_factor"):
        settings_from_values({**defaults, "search_factor": 8.0})


@pytest.mark.parametrize("parser", [replay_parser, demo_parser])
def test_replay_and_demo_offer_every_option(parser) -> None:
    head = ["bag"] if parser is replay_parser else []
    args = [f"--{name.replace('_', '-')}={value}" for name, value in CHANGED.items()]
    assert tracker_config_from(parser().parse_args(head)) == TrackerConfig()
    assert tracker_config_from(parser().parse_args(head + args)) == TrackerConfig(**CHANGED)
    with pytest.raises(SystemExit):
        parser().parse_args(head + ["--score-threshold", "2"])


def test_the_demo_passes_the_options_it_was_given_to_its_node() -> None:
    assert node_parameters(TrackerConfig()) == {"checkpoint": "tiny"}
    passed = node_parameters(TrackerConfig(**CHANGED))
    assert passed == {name: str(value) for name, value in CHANGED.items()}


def test_an_eval_spec_takes_every_option_but_the_checkpoint() -> None:
    given = {name: value for name, value in CHANGED.items() if name != "checkpoint"}
    spec = parse_tracker_spec("mambatrack:paper," + ",".join(f"{k}={v}" for k, v in given.items()))
    assert spec.tracker_config() == TrackerConfig(**CHANGED)
    assert "-enh_never" in spec.name and "-lost_frames_7" in spec.name and "cpu" not in spec.name
    assert parse_tracker_spec("mambatrack").tracker_config() == TrackerConfig()
    with pytest.raises(ValueError, match="bad option 'checkpoint=paper'"):
        parse_tracker_spec("mambatrack,checkpoint=paper")
    with pytest.raises(ValueError, match="size_rate must be a number in \\(0, 1\\], got 2.0"):
        parse_tracker_spec("mambatrack,size_rate=2")


def test_the_readme_table_gives_every_tracker_option_its_default() -> None:
    """The README's tracker-parameter table is written by hand: each row's defaults must be the options' own."""
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    table = readme.split("| parameter | default | what |", 1)[1].split("\n\n", 1)[0]
    documented = {}
    for line in table.splitlines()[2:]:
        names, defaults = (cell.strip() for cell in line.strip("|").split("|")[:2])
        names, defaults = [n.strip(" `") for n in names.split(",")], [d.strip(" `") for d in defaults.split(",")]
        assert len(names) == len(defaults), line
        documented.update(zip(names, (yaml.safe_load(d) if d != '""' else "" for d in defaults)))
    assert set(documented) == set(OPTIONS)
    for name, opt in OPTIONS.items():
        assert documented[name] == opt.default, (name, documented[name], opt.default)


def test_numpy_scalars_are_numbers_and_come_out_as_python_ones() -> None:
    import numpy as np

    config = TrackerConfig(lost_frames=np.int64(3), score_threshold=np.float32(0.5))
    assert (config.lost_frames, config.score_threshold) == (3, 0.5)
    assert type(config.lost_frames) is int and type(config.score_threshold) is float
