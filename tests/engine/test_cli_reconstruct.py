"""priormap-reconstruct's flags become load_config overrides, merged and validated with the preset and --config."""
import json
from pathlib import Path

from engine.cli.reconstruct import build_parser, main, mapper_config


def test_flags_override_the_config_file_and_the_preset(tmp_path):
    config_file = tmp_path / "config.json"
    config_file.write_text(json.dumps({"priors": {"mode": "gt", "keyframe_synthesis": True},
                                       "checkpoint": {"every_n_frames": 7}}))
    args = build_parser().parse_args(["data/seq0", "--out", "run", "--preset", "fast", "--config", str(config_file),
                                      "--seed", "3", "--checkpoint-every", "5", "--mesh-every", "4",
                                      "--library", "lib", "--prior-mode", "auto", "--no-keyframe-synthesis",
                                      "--freeze-prior-grids"])
    config = mapper_config(args)
    assert (config.seed, config.backend) == (3, "cpu")
    assert config.checkpoint.every_n_frames == 5 and config.meshing.every_n_frames == 4
    assert config.priors.library == str(Path("lib").resolve())
    assert config.priors.mode == "auto" and config.priors.keyframe_synthesis is False and config.priors.freeze_grids
    # without the flags, the file's values stand
    plain = mapper_config(build_parser().parse_args(["data/seq0", "--out", "run", "--config", str(config_file)]))
    assert plain.checkpoint.every_n_frames == 7 and plain.priors.mode == "gt" and plain.priors.keyframe_synthesis


def test_a_flag_the_config_refuses_is_one_error_line(tmp_path, capsys):
    config_file = tmp_path / "config.json"
    config_file.write_text(json.dumps({"priors": {"nonsense": 1}}))
    assert main(["data/seq0", "--out", str(tmp_path / "run"), "--config", str(config_file)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "nonsense" in err[0]
    assert not (tmp_path / "run").exists()
