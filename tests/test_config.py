"""Config parsing, presets and the shipped config files."""

import json

import pytest

import avggt
from avggt import AVGGTConfig, get_preset, sigma_to_strides
from avggt.adapters.registry import resolve_config


def test_paper_sigma_mapping():
    assert {s: sigma_to_strides(s) for s in (1, 2, 4, 6, 9)} == {1: (1, 1), 2: (1, 2), 4: (2, 2), 6: (2, 3), 9: (3, 3)}


@pytest.mark.parametrize("sigma,strides", [(8, (2, 4)), (12, (3, 4)), (7, (1, 7)), (16, (4, 4)), ((3, 2), (3, 2)), ([1, 5], (1, 5))])
def test_other_sigmas(sigma, strides):
    assert sigma_to_strides(sigma) == strides


@pytest.mark.parametrize("bad", [0, -4, 2.5, "4", True, (2, 0), (1, 2, 3), None])
def test_bad_sigma_is_named(bad):
    with pytest.raises(ValueError, match="sigma must be a positive int .* or a pair"):
        AVGGTConfig(sigma=bad)


def test_presets_are_the_papers():
    vggt, pi3, pi3x = (get_preset(f) for f in ("vggt", "pi3", "pi3x"))
    assert (vggt.t_early, vggt.keep_first_frame, vggt.sigma) == (9, True, 4)
    for p in (pi3, pi3x):
        assert (p.t_early, p.keep_first_frame, p.sigma) == (10, False, 4)
    for p in (vggt, pi3, pi3x):
        assert (p.diagonal, p.mean, p.mean_weight, p.t_end) == (True, True, "single", None)


def test_every_shipped_config_loads_and_ablation_rows_exist():
    names = avggt.available_configs()
    for name in names:
        AVGGTConfig.from_file(name)
    rows = {
        "vggt_sigma2": dict(sigma=2), "vggt_sigma4": dict(sigma=4), "vggt_sigma6": dict(sigma=6), "vggt_sigma9": dict(sigma=9),
        "pi3_sigma9": dict(sigma=9, family="pi3"), "vggt_g2f_only": dict(sigma=1), "vggt_sigma2_minus": dict(sigma=2, t_end=19),
        "vggt_subsample_only": dict(diagonal=False, mean=False), "vggt_with_diagonal": dict(diagonal=True, mean=False),
        "vggt_with_mean": dict(diagonal=False, mean=True), "vggt_fully_subsample": dict(keep_first_frame=False),
    }
    for name, fields in rows.items():
        cfg = AVGGTConfig.from_file(name)
        assert all(getattr(cfg, k) == v for k, v in fields.items()), name


def test_from_file_rejects_unknown_keys(tmp_path):
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"sigma": 4, "stride": 2}))
    with pytest.raises(ValueError, match=r"unknown config keys \['stride'\]"):
        AVGGTConfig.from_file(path)
    with pytest.raises(FileNotFoundError, match="neither a file nor one of"):
        AVGGTConfig.from_file("no_such_config")


def test_round_trip_and_resolve(tmp_path):
    cfg = AVGGTConfig(sigma=(2, 3), mean_weight="count")
    path = tmp_path / "c.json"
    path.write_text(json.dumps(cfg.to_dict()))
    assert AVGGTConfig.from_file(path) == cfg
    resolved = resolve_config(cfg, "vggt", 24)
    assert (resolved.t_early, resolved.keep_first_frame, resolved.family) == (9, True, "vggt")
    with pytest.raises(ValueError, match=r"t_early must be in 0..24"):
        resolve_config(cfg.replace(t_early=25), "vggt", 24)
    with pytest.raises(ValueError, match=r"t_end must be in 0..17"):
        resolve_config(cfg.replace(t_end=18), "pi3", 18)
    with pytest.raises(ValueError, match="config is for family 'vggt' but the model is 'pi3'"):
        resolve_config(get_preset("vggt"), "pi3", 18)


@pytest.mark.parametrize(
    "field,value,message",
    [("mean_weight", "sum", "mean_weight must be one of 'single', 'count'"),
     ("backend", "cuda", "backend must be one of 'auto', 'reference', 'sdpa', 'flash_attn'"),
     ("t_early", -1, "t_early must be a non-negative int"), ("diagonal", 1, "diagonal must be True or False"),
     ("family", "", "family must be a family name or None")],
)
def test_bad_fields_are_named(field, value, message):
    with pytest.raises(ValueError, match=message):
        AVGGTConfig(**{field: value})


def test_memory_mode_is_one_field_checked_by_name(tmp_path):
    with pytest.raises(ValueError, match=r"memory must be one of 'all' \(exact\), 'heads' \(exact\), 'chunked' \(exact\), 'offload' \(exact\), 'bf16' \(lossy\); got 'fast'"):
        AVGGTConfig(memory="fast")
    for bad in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match="chunk_frames must be a positive int"):
            AVGGTConfig(chunk_frames=bad)
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"memory": "chunked", "chunk_tokens": 100}))
    cfg = AVGGTConfig.from_file(path)
    assert (cfg.memory, cfg.chunk_tokens, cfg.chunk_frames) == ("chunked", 100, 8)
    assert AVGGTConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown config keys \\['keep_intermediates'\\]"):
        AVGGTConfig.from_dict({"keep_intermediates": "heads"})


def test_a_config_for_an_unknown_family_is_refused_by_name():
    with pytest.raises(ValueError, match="config family must be one of 'vggt', 'pi3', 'pi3x'"):
        resolve_config(AVGGTConfig(family="dust3r"), "vggt", 24)
