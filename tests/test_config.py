"""The configuration: the packaged defaults agree with the dataclasses, and every number has
a checked range (issue 18: a NaN, negative or meaningless zero is a config error, exit 2)."""

from __future__ import annotations

import os

import pytest
import torch
import yaml

from clothcap_torch.cli import main


def test_the_yaml_defaults_are_the_dataclass_defaults():
    """configs/default.yaml and the dataclasses in config/sections.py hold every default twice (the
    YAML documents them): they must agree key for key."""
    from clothcap_torch.config import Config, default_config_path

    ours = Config().to_dict()
    packaged = yaml.safe_load(default_config_path().read_text())
    assert sorted(packaged) == sorted(ours)
    differ = []
    for section, values in ours.items():
        assert sorted(packaged[section]) == sorted(values), section
        for key, value in values.items():
            there = packaged[section][key]
            value = list(value) if isinstance(value, tuple) else value
            if isinstance(there, str) and isinstance(value, float):
                there = float(there)      # YAML 1.1 reads 1e5 as a string
            if there != value:
                differ.append(f"{section}.{key}: {value!r} in config/sections.py, "
                              f"{there!r} in YAML")
    assert not differ


def _numeric_fields():
    import dataclasses

    from clothcap_torch.config import Config

    config = Config()
    for section in dataclasses.fields(Config):
        obj = getattr(config, section.name)
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            items = value if isinstance(value, tuple) else (value,)
            if f.name in obj.RANGES or any(isinstance(v, (int, float)) and not isinstance(
                    v, bool) for v in items):
                yield section.name, f.name, value, obj.RANGES.get(f.name)


def test_every_numeric_setting_has_a_range():
    missing = [f"{s}.{k}" for s, k, _, kind in _numeric_fields() if kind is None]
    assert not missing


@pytest.mark.parametrize("bad", ["nan", "-inf", "-2"])
def test_every_numeric_setting_refuses_nan_inf_and_negative(bad):
    from clothcap_torch.config import ConfigError, load_config

    accepted = []
    for section, key, value, _ in _numeric_fields():
        text = f"[{bad}]" if isinstance(value, tuple) else bad
        if isinstance(value, int) and not isinstance(value, bool) and bad != "-2":
            continue   # an integer setting given NaN is a type error (tested below)
        try:
            load_config(overrides=[f"{section}.{key}={text}"])
        except ConfigError:
            continue
        accepted.append(f"{section}.{key}={text}")
    assert not accepted


def test_zero_where_meaningless_is_refused():
    from clothcap_torch.config import ConfigError, load_config

    for override in ("align.model_rounds=0", "align.model_iterations=0",
                     "align.free_iterations=0", "align.track_pose_iterations=0",
                     "multi_cloth.template_iterations=0", "segment.inner_iterations=0",
                     "retarget.undress_iterations=0", "retarget.undress_history=0",
                     "multi_cloth.lbfgs_history=0", "align.max_mean_residual=0",
                     "multi_cloth.track_sigmas=[0.003, 0]", "runtime.threads=0",
                     "runtime.blas_threads=0", "align.model_sigmas=[]",
                     "retarget.undress_sigmas=[]",
                     "align.model_rounds=nan"):
        with pytest.raises(ConfigError):
            load_config(overrides=[override])
    # zero where it means "off" stays allowed
    load_config(overrides=["segment.w_geometry=0", "segment.first_frame_rounds=0",
                           "align.w_pose_prior=0"])


def test_runtime_sets_the_threads_of_numpy_and_scipy_blas_and_of_openexr_too():
    """runtime.blas_threads reaches the OpenBLAS of numpy and of scipy (threadpoolctl),
    runtime.threads torch, runtime.exr_threads OpenEXR's compression (by default every core
    the process may use); all are put back afterwards (conftest: BLAS 1)."""
    import OpenEXR
    from threadpoolctl import threadpool_info

    from clothcap_torch.config import RuntimeConfig
    from clothcap_torch.config.sections import limit_blas_threads

    torch_threads, exr_threads = torch.get_num_threads(), OpenEXR.global_thread_count()
    try:
        RuntimeConfig(threads=3, blas_threads=2).apply()
        blas = {i["filepath"]: i["num_threads"] for i in threadpool_info()
                if i["user_api"] == "blas"}
        assert len(blas) >= 2 and set(blas.values()) == {2}, blas   # numpy's and scipy's
        assert torch.get_num_threads() == 3
        assert OpenEXR.global_thread_count() == len(os.sched_getaffinity(0))
        RuntimeConfig(threads=1, exr_threads=5).apply()
        assert torch.get_num_threads() == 1 and OpenEXR.global_thread_count() == 5
    finally:
        limit_blas_threads(1)
        torch.set_num_threads(torch_threads)
        OpenEXR.set_global_thread_count(exr_threads)
    assert {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"} == {1}


@pytest.mark.parametrize("override", ["align.w_pose_prior=-1", "align.max_mean_residual=nan"])
def test_cli_refuses_bad_settings_before_any_work(tmp_path, capsys, override):
    out = tmp_path / "out"
    assert main(["align", str(tmp_path), "--out", str(out), "--set", override]) == 2
    assert "config key" in capsys.readouterr().err and not out.exists()


@pytest.mark.parametrize("kind, rings, missing", [("dress", "neck: [neck, torso]", "hem"),
                                                  ("skirt", "hem: [thigh_l]", "waist")])
def test_a_skirt_or_dress_without_the_rings_its_template_makes_is_refused(tmp_path, kind,
                                                                          rings, missing):
    """A skirt's template makes rings ``waist`` and ``hem``, a dress's ``hem``: a
    configuration that does not name them is refused on loading, naming what it lacks."""
    from clothcap_torch.config import ConfigError, load_garment_config

    path = tmp_path / "outfit.yaml"
    path.write_text(f"""name: outfit
skin: {{prior: {{likely: [head]}}}}
garments:
  - name: g
    type: {kind}
    prior: {{likely: [hips]}}
    rings:
      {rings}
""")
    with pytest.raises(ConfigError, match=f"lacks the rings \\['{missing}'\\]"):
        load_garment_config(path)
