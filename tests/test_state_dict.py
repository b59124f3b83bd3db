"""Our state dict has every key and shape of the official manifests (../shared/parity/*.tsv).

Models are built on the meta device ("empty" init), so these tests allocate no weights.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

import mvsa
from mvsa.config import UnsupportedResolutionError, load_config

from conftest import TRAINING_ONLY_PREFIXES, manifest_rows


@pytest.mark.parametrize("kind", ["hero", "dot"])
def test_state_dict_matches_the_official_manifest(kind, parity_dir, fill_weights):
    rows = manifest_rows(parity_dir, kind, fill_weights)
    model = mvsa.build_model(kind, (480, 640), init="empty")
    ours = model.state_dict()
    params = dict(model.named_parameters())
    manifest = {key: (tuple(shape), dtype, role) for key, shape, dtype, role in rows}

    missing = [k for k in manifest if k not in ours]
    assert all(k.startswith(TRAINING_ONLY_PREFIXES) for k in missing), missing
    assert sorted(missing) == sorted(k for k in manifest if k.startswith(TRAINING_ONLY_PREFIXES))
    assert [k for k in ours if k not in manifest] == []  # no extra keys
    for key, tensor in ours.items():
        shape, dtype, role = manifest[key]
        assert tuple(tensor.shape) == shape, key
        assert str(tensor.dtype).replace("torch.", "") == dtype, key
        assert (key in params) == (role == "parameter"), key
    assert sum(p.numel() for p in params.values()) == sum(
        torch.Size(shape).numel() for shape, _, role in manifest.values() if role == "parameter"
    )


def test_computed_buffers_have_the_recipe_values():
    """The buffers the recipe leaves to the model (RECIPE.md, 'Buffers')."""
    model = mvsa.build_model("dot", (480, 640), init="empty")
    cv = model.cost_volume
    torch.testing.assert_close(cv.linear_ramp_1d11, torch.linspace(0, 1, 64).view(1, 64, 1, 1), rtol=0, atol=0)
    assert cv.projector.eps.shape == (1, 1, 1) and float(cv.projector.eps) == pytest.approx(1e-8, rel=1e-6)
    pix = cv.backprojector.pix_coords_13N
    assert pix.shape == (1, 3, 120 * 160)
    grid = pix[0].view(3, 120, 160)
    assert float(grid[0, 0, 0]) == 0.5 and float(grid[1, 0, 0]) == 0.5 and float(grid[2].min()) == 1.0
    assert float(grid[0, 7, 3]) == 3.5 and float(grid[1, 7, 3]) == 7.5  # x fastest
    assert float(pix[0, 0, 1]) == 1.5 and float(pix[0, 1, 160]) == 1.5
    a = torch.tensor([1.0, 3.0, 3.0, 1.0])
    blur = model.matching_model.net[3][1].filt
    assert blur.shape == (64, 1, 4, 4)
    torch.testing.assert_close(blur, (torch.outer(a, a) / 64).expand(64, 1, 4, 4), rtol=0, atol=0)
    bn = model.matching_model.net[1]
    assert float(bn.running_mean.abs().max()) == 0 and float((bn.running_var - 1).abs().max()) == 0


def test_other_resolution_builds_its_grid_and_loads_a_480x640_state_dict():
    """A checkpoint holds the 120x160 pixel grid; a 384x512 model keeps its own 96x128 one."""
    source = mvsa.build_model("dot", (480, 640), init="empty")
    target = mvsa.build_model("dot", (384, 512), init="empty")
    assert target.resolution == (384, 512)
    assert target.cost_volume.backprojector.pix_coords_13N.shape == (1, 3, 96 * 128)
    target.load_state_dict(source.state_dict(), strict=True, assign=True)
    pix = target.cost_volume.backprojector.pix_coords_13N
    assert pix.shape == (1, 3, 96 * 128) and float(pix[0, 0, 127]) == 127.5
    target.resolution = (256, 320)  # re-initialises the grid
    assert target.cost_volume.backprojector.pix_coords_13N.shape == (1, 3, 64 * 80)


def test_configs_define_the_architecture():
    hero, dot = load_config("hero"), load_config("dot")
    assert (hero.cost_volume, dot.cost_volume) == ("view_agnostic_mlp", "dot")
    assert hero.num_depth_planes == 64 and hero.matching_scale == 0.25 and hero.resolution == (480, 640)
    assert hero.mono_layers == (0, 2, 4, 5, 8, 11) and hero.fused_blocks == (2, 5, 8, 11)
    assert hero.mlp_channels == (46, 32, 32, 2)
    # the builder really reads the config: fewer planes change the patchifier's first conv
    model = mvsa.build_model(config=dataclasses.replace(dot, num_depth_planes=32), init="empty")
    assert model.cost_volume_net.patch_embed.convs["ds_conv_0"].conv1.weight.shape == (128, 32, 3, 3)
    assert model.cost_volume.linear_ramp_1d11.shape == (1, 32, 1, 1)


@pytest.mark.parametrize("resolution", [(470, 640), (480, 630), (32, 32), (480,)])
def test_unsupported_resolutions_are_refused(resolution):
    with pytest.raises(UnsupportedResolutionError, match="resolution"):
        mvsa.build_model("dot", resolution, init="empty")


def test_meta_init_allocates_no_parameters_and_loads_by_assignment():
    model = mvsa.build_model("dot", (480, 640), init="meta")
    assert all(p.device.type == "meta" for p in model.parameters())
    assert all(b.device.type == "cpu" for b in model.buffers())
    assert float(model.cost_volume.backprojector.pix_coords_13N[0, 0, 1]) == 1.5
    part = {k: torch.zeros(v.shape) for k, v in model.state_dict().items() if k.startswith("matching_model.net.8")}
    result = model.load_state_dict(part, strict=False, assign=True)
    assert not result.unexpected_keys and "matching_model.net.8.weight" not in result.missing_keys
    assert model.matching_model.net[8].weight.device.type == "cpu"


def test_unknown_kind_is_refused():
    with pytest.raises(ValueError, match="hero"):
        mvsa.build_model("giant", init="empty")


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d.pop("num_depth_planes"), r"missing keys \['num_depth_planes'\]"),
        (lambda d: d["vit"].update(num_head=12), r"vit: unknown keys \['num_head'\]"),
        (lambda d: d.update(cost_volume="mlp"), r"cost_volume must be one of \('view_agnostic_mlp', 'dot'\)"),
        (lambda d: d.update(fused_blocks=5), r"fused_blocks must be a list, got 5"),
    ],
    ids=["missing-key", "misspelt-vit-key", "unknown-cost-volume", "scalar-for-a-list"],
)
def test_a_malformed_architecture_file_is_named_with_what_is_wrong(tmp_path, monkeypatch, edit, message):
    import yaml

    import mvsa.config

    data = yaml.safe_load(mvsa.config.config_file("mvsa_dot.yaml").read_text(encoding="utf-8"))
    edit(data)
    path = tmp_path / "mvsa_dot.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    monkeypatch.setattr(mvsa.config, "config_file", lambda name: tmp_path / name)
    with pytest.raises(mvsa.config.ConfigFileError, match=message) as caught:
        mvsa.build_model("dot", init="meta")
    assert str(path) in str(caught.value) and "restore the file" in str(caught.value)
    (tmp_path / "mvsa_dot.yaml").unlink()
    with pytest.raises(mvsa.config.ConfigFileError, match="mvsa_dot.yaml not found"):
        load_config("dot")
