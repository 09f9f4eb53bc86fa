"""The learned cross-view front end: encoders, checkpoints, training, resume, data loaders and the stage-1 back end.

Everything runs on the CPU in seconds: the CPU-sized architecture (``cpu_small``) at 48 px, and procedural pairs
whose street panorama and satellite tile share a location's colours (learnable, so training must help)."""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from peng_geo.crossview import CrossViewError, CrossViewModel, ModelSpec, load_model, save_model
from peng_geo.crossview.checkpoint import convert_backbone, load_backbone, read_state
from peng_geo.crossview.data import ArrayPairs, CsvPairs, Subset, satellite_view, to_tensor
from peng_geo.crossview.model import ConvNeXt, count_parameters
from peng_geo.crossview.train import TrainConfig, embed_pairs, evaluate_pairs, recall_metrics, train

SMALL = ModelSpec(arch="cpu_small", street_size=(48, 36), satellite_size=(48, 48))


@pytest.fixture(autouse=True)
def one_thread():
    """Single-threaded torch, so results are bit-for-bit reproducible (restored afterwards)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def colour_pairs(n: int, seed: int) -> ArrayPairs:
    """n locations: each has two colours; the panorama shows colour A above the horizon and B below, the tile
    A in its upper-left half and B elsewhere (plus noise), so the street view predicts the tile."""
    rng = np.random.default_rng(seed)
    panos, tiles = [], []
    for _ in range(n):
        a, b = rng.uniform(20, 235, 3), rng.uniform(20, 235, 3)
        pano = np.empty((64, 128, 3))
        pano[:32], pano[32:] = a, b
        tile = np.empty((64, 64, 3))
        tile[:] = b
        tile[np.triu_indices(64)] = a
        panos.append(np.clip(pano + rng.normal(0, 8, pano.shape), 0, 255).astype(np.uint8))
        tiles.append(np.clip(tile + rng.normal(0, 8, tile.shape), 0, 255).astype(np.uint8))
    return ArrayPairs(panos, rng.uniform(0, 360, n), tiles, positions=rng.uniform(0, 200, (n, 2)))


def small_cfg(**kw) -> TrainConfig:
    base = dict(arch="cpu_small", image_size=48, epochs=2, batch_size=8, lr=1e-3, device="cpu", seed=3)
    return TrainConfig(**{**base, **kw})


# ---------------------------------------------------------------------------------------------- encoders
def test_convnext_tiny_has_timms_keys_and_size():
    enc = ConvNeXt("convnext_tiny", 768)
    keys = set(enc.state_dict())
    # timm's convnext_tiny(num_classes=0): 180 tensors, 27,820,128 parameters.
    assert len(keys) == 180 and count_parameters(enc) == 27_820_128
    for k in ("stem.0.weight", "stem.1.bias", "stages.0.blocks.2.gamma", "stages.1.downsample.0.weight",
              "stages.1.downsample.1.weight", "stages.2.blocks.8.conv_dw.weight", "stages.2.blocks.8.mlp.fc2.bias",
              "stages.3.blocks.2.norm.weight", "head.norm.weight"):
        assert k in keys, k
    assert not any(k.startswith("stages.0.downsample") or k.startswith("head.fc") for k in keys)


@pytest.mark.parametrize("arch", ["convnext_tiny", "cpu_small"])
def test_encoders_give_768d_unit_vectors(arch):
    torch.manual_seed(0)
    m = CrossViewModel(ModelSpec(arch=arch)).eval()
    with torch.no_grad():
        s = m.embed_street(torch.rand(2, 3, 36, 48))
        g = m.embed_satellite(torch.rand(3, 3, 48, 48))
    assert s.shape == (2, 768) and g.shape == (3, 768)
    assert torch.allclose(s.norm(dim=1), torch.ones(2), atol=1e-5)
    assert torch.allclose(g.norm(dim=1), torch.ones(3), atol=1e-5)
    # no weight sharing: the two encoders are separate parameters
    assert m.street.stem[0].weight.data_ptr() != m.satellite.stem[0].weight.data_ptr()


def test_satellite_view_turns_heading_up():
    tile = np.zeros((100, 100, 3), np.uint8)
    tile[45:55, 65:80] = 255                      # a white mark east of the centre
    up = satellite_view(tile, (50, 50), 90.0)     # facing east: the mark must come to the top
    assert up[5:13, 22:27].mean() > 200 and up[25:, :].mean() < 5 and up[:, 32:].mean() < 5
    west = satellite_view(tile, (50, 50), 270.0)  # facing west: the mark is behind, at the bottom
    assert west[37:45, 22:27].mean() > 200 and west[:25].mean() < 5
    north = satellite_view(tile, (50, 50), None)  # the whole tile, north up
    assert north[23:27, 33:39].mean() > 200 and north[:, :30].mean() < 5


# ---------------------------------------------------------------------------------------------- checkpoints
def test_checkpoint_roundtrip_gives_identical_embeddings(tmp_path):
    torch.manual_seed(1)
    m = CrossViewModel(SMALL).eval()
    x = torch.rand(2, 3, 36, 48)
    path = save_model(m, tmp_path / "m.safetensors", {"note": "test"})
    m2, report = load_model(path)
    assert report.ok and report.loaded == len(m.state_dict()) and m2.spec == SMALL
    with torch.no_grad():
        assert torch.equal(m.embed_street(x), m2.embed_street(x))
        assert torch.equal(m.embed_satellite(x), m2.embed_satellite(x))
    # a torch file of the same keys loads too (weights_only=True; spec inferred from the shapes)
    torch.save(m.state_dict(), tmp_path / "m.pt")
    m3, _ = load_model(tmp_path / "m.pt", ModelSpec(arch="cpu_small", street_size=(48, 36)))
    with torch.no_grad():
        assert torch.equal(m.embed_street(x), m3.embed_street(x))
    m4, _ = load_model(tmp_path / "m.pt")
    assert m4.spec.arch == "cpu_small" and m4.spec.embed_dim == 768


def test_bad_checkpoints_give_clear_errors(tmp_path):
    m = CrossViewModel(SMALL)
    with pytest.raises(CrossViewError, match=r"nope\.safetensors.*not found"):
        load_model(tmp_path / "nope.safetensors")
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all")
    with pytest.raises(CrossViewError, match=r"corrupt\.safetensors.*not a valid safetensors"):
        load_model(corrupt)
    good = save_model(m, tmp_path / "good.safetensors")
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(good.read_bytes()[:-1000])
    with pytest.raises(CrossViewError, match="cut.safetensors"):
        load_model(cut)
    # mismatched: the wrong architecture asked for
    with pytest.raises(CrossViewError, match=r"good\.safetensors holds a cpu_small.*convnext_atto"):
        load_model(good, ModelSpec(arch="convnext_atto"))
    # missing and unexpected keys are named
    state = {k: v for k, v in m.state_dict().items() if not k.startswith("satellite.head")}
    state["street.extra.weight"] = torch.zeros(3)
    from safetensors.torch import save_file
    save_file(state, str(tmp_path / "partial.safetensors"))
    with pytest.raises(CrossViewError) as exc:
        load_model(tmp_path / "partial.safetensors")
    text = str(exc.value)
    assert "partial.safetensors" in text and "missing keys (satellite.head.norm" in text
    assert "unexpected keys (street.extra.weight)" in text
    # a wrongly shaped tensor is named with both shapes
    state = dict(m.state_dict())
    state["street.stem.0.weight"] = torch.zeros(24, 3, 2, 2)
    save_file(state, str(tmp_path / "shape.safetensors"))
    with pytest.raises(CrossViewError, match=r"wrong shape \(street\.stem\.0\.weight: file \(24, 3, 2, 2\)"):
        load_model(tmp_path / "shape.safetensors")
    # a pickled object is refused by weights_only=True
    import argparse
    torch.save({"model": m.state_dict(), "args": argparse.Namespace(lr=1)}, tmp_path / "pickle.pt")
    with pytest.raises(CrossViewError, match=r"pickle\.pt.*weights_only=True"):
        load_model(tmp_path / "pickle.pt")


def test_single_timm_backbone_converts_into_both_encoders(tmp_path):
    torch.manual_seed(2)
    backbone = ConvNeXt("cpu_small", 192)     # like convnext_tiny's 768: the last stage's width, no head.fc
    state = {f"model.{k}": v for k, v in backbone.state_dict().items()}     # Sample4Geo's layout
    state["model.head.fc.weight"] = torch.zeros(1000, 192)                  # an ImageNet classifier, ignored
    state["model.head.fc.bias"] = torch.zeros(1000)
    state["logit_scale"] = torch.tensor(3.0)
    torch.save(state, tmp_path / "s4g.pth")
    report = convert_backbone(tmp_path / "s4g.pth", tmp_path / "two.safetensors")
    assert report.ok and report.ignored == ["head.fc.weight", "head.fc.bias"]
    m, _ = load_model(tmp_path / "two.safetensors")
    assert m.spec.arch == "cpu_small" and m.spec.embed_dim == 192
    x = torch.rand(1, 3, 48, 48)
    with torch.no_grad():
        ref = backbone.eval()(x)
        assert torch.allclose(m.embed_street(x), ref, atol=1e-6)
        assert torch.allclose(m.embed_satellite(x), ref, atol=1e-6)
    assert float(m.logit_scale.detach()) == 3.0
    with pytest.raises(CrossViewError, match=r"s4g\.pth does not match the model: .*wrong shape"):
        load_backbone(CrossViewModel(ModelSpec(arch="convnext_atto")), tmp_path / "s4g.pth")


# ---------------------------------------------------------------------------------------------- training
def test_few_training_steps_lower_the_loss(tmp_path):
    pairs = colour_pairs(16, seed=0)
    cfg = small_cfg(epochs=3)
    torch.manual_seed(cfg.seed)
    before = evaluate_pairs(CrossViewModel(cfg.spec), pairs, device="cpu")["loss"]
    result = train(cfg, pairs, pairs, tmp_path / "run", progress=False, log=None)
    h = result["history"]
    assert len(h) == 3 and h[-1]["val_loss"] < before - 0.2
    assert h[-1]["train_loss"] < h[0]["train_loss"]
    for name in ("model.safetensors", "best.safetensors", "train_state.pt", "history.json", "curves.png"):
        assert (tmp_path / "run" / name).stat().st_size > 0
    assert json.loads((tmp_path / "run" / "history.json").read_text())[-1]["epoch"] == 3


def test_resume_continues_from_the_saved_step_and_matches_an_uninterrupted_run(tmp_path):
    pairs = colour_pairs(20, seed=1)
    val = colour_pairs(6, seed=2)
    cfg = small_cfg(epochs=2, hard_negatives=True)          # 3 batches per epoch
    full = train(cfg, pairs, val, tmp_path / "full", progress=False, log=None)
    part = train(cfg, pairs, val, tmp_path / "part", progress=False, log=None, max_steps=4)
    assert part["final"] is None and part["stopped_at"] == 4 and len(part["history"]) == 1
    with pytest.raises(CrossViewError, match="already holds a training run"):
        train(cfg, pairs, val, tmp_path / "part", progress=False, log=None)
    with pytest.raises(CrossViewError, match="other settings.*lr"):
        train(small_cfg(epochs=2, hard_negatives=True, lr=5e-4), pairs, val, tmp_path / "part", resume=True,
              progress=False, log=None)
    logs = []
    done = train(cfg, pairs, val, tmp_path / "part", resume=True, progress=False, log=logs.append)
    assert "epoch 2, step 1 (4 steps done)" in logs[0]
    assert done["stopped_at"] == full["stopped_at"] == 6
    a, _ = read_state(tmp_path / "full" / "model.safetensors")
    b, _ = read_state(tmp_path / "part" / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    strip = [{k: v for k, v in h.items() if k != "train_seconds"} for h in full["history"]]
    assert strip == [{k: v for k, v in h.items() if k != "train_seconds"} for h in done["history"]]


def test_trained_model_beats_random_weights_on_held_out_locations(tmp_path):
    train_set, held_out = colour_pairs(48, seed=4), colour_pairs(24, seed=5)
    cfg = small_cfg(epochs=4)
    train(cfg, train_set, None, tmp_path / "run", progress=False, log=None)
    trained, _ = load_model(tmp_path / "run" / "model.safetensors")
    torch.manual_seed(cfg.seed)
    random = CrossViewModel(cfg.spec)
    r_trained = evaluate_pairs(trained, held_out)
    r_random = evaluate_pairs(random, held_out)
    assert r_trained["r@5"] > r_random["r@5"] + 0.15 and r_trained["r@5"] > 2 * r_trained["chance@5"]
    assert r_trained["r@1"] > r_random["r@1"]


def test_recall_metrics_and_chance():
    sims = np.eye(200) + np.random.default_rng(0).normal(0, 0.01, (200, 200))
    m = recall_metrics(sims)
    assert m["r@1"] == 1.0 and m["k@1%"] == 2 and m["chance@5"] == 5 / 200
    m = recall_metrics(-np.eye(200))
    assert m["r@10"] == 0.0


# ---------------------------------------------------------------------------------------------- data loaders
def test_cvusa_layout_csv_loader(tmp_path):
    rng = np.random.default_rng(0)
    (tmp_path / "bingmap").mkdir()
    (tmp_path / "streetview").mkdir()
    rows = []
    for k in range(3):
        cv2.imwrite(str(tmp_path / "bingmap" / f"{k:07d}.jpg"), rng.integers(0, 255, (75, 75, 3), dtype=np.uint8))
        cv2.imwrite(str(tmp_path / "streetview" / f"{k:07d}.jpg"), rng.integers(0, 255, (56, 308, 3), np.uint8))
        rows.append(f"bingmap/{k:07d}.jpg,streetview/{k:07d}.jpg,annotations/{k:07d}.png")
    (tmp_path / "splits").mkdir()
    csv_path = tmp_path / "splits" / "train.csv"
    csv_path.write_text("\n".join(rows) + "\n")
    with pytest.raises(CrossViewError, match=r"line 1: aerial image .*bingmap.*not found"):
        CsvPairs(csv_path)                      # paths are relative to the CSV's folder ...
    pairs = CsvPairs(csv_path, root=tmp_path)   # ... or to a given root
    assert len(pairs) == 3 and pairs.positions is None
    pano, centre = pairs.panorama(1)
    assert pano.shape == (154, 308, 3) and centre == 0.0          # CVUSA's band padded to 2:1
    street, tile = pairs.pair(0, pairs.sample(0, np.random.default_rng(1)), SMALL)
    assert street.shape == (36, 48, 3) and tile.shape == (48, 48, 3)
    # a header row, lat/lon columns (positions), and its own folder as root
    lines = ["aerial,ground,lat,lon"] + [f"bingmap/{k:07d}.jpg,streetview/{k:07d}.jpg,40.7{k},-73.9" for k in range(3)]
    (tmp_path / "with_gps.csv").write_text("\n".join(lines))
    gps = CsvPairs(tmp_path / "with_gps.csv")
    assert len(gps) == 3 and gps.positions.shape == (3, 2) and abs(gps.positions[1, 1] - gps.positions[0, 1]) > 1000
    (tmp_path / "short.csv").write_text("bingmap/0000000.jpg\n")
    with pytest.raises(CrossViewError, match=r"short\.csv, line 1: expected 'aerial path, ground path"):
        CsvPairs(tmp_path / "short.csv")
    x, y = to_tensor([street], (48, 36)), to_tensor([tile], (48, 48))
    assert x.shape == (1, 3, 36, 48) and 0 <= float(x.min()) and float(y.max()) <= 1


def test_subset_and_embeddings_are_deterministic():
    pairs = colour_pairs(6, seed=6)
    sub = Subset(pairs, [1, 3, 5])
    torch.manual_seed(0)
    m = CrossViewModel(SMALL)
    s1, g1 = embed_pairs(m, sub)
    s2, g2 = embed_pairs(m, sub)
    assert torch.equal(s1, s2) and torch.equal(g1, g2) and s1.shape == (3, 768)


# ---------------------------------------------------------------------------------------------- the back end
def _mini_city(root, pairs: ArrayPairs):
    """A 2 x 1 block grid whose every node's tile is one of ``pairs``' tiles (saved beside the graph)."""
    from peng_geo.graph import build_grid_graph
    from peng_geo.graph.io import save_graph
    from peng_geo.imagery import save_image
    g = build_grid_graph(2, 1, 60.0, secondary_spacing_m=20.0)
    refs = []
    for i in range(g.num_nodes):
        save_image(root / "satellite" / f"{i}.png", pairs.tile(i % len(pairs)))
        refs.append(f"satellite/{i}.png")
    g = g.replace_nodes(satellite_images=refs)
    save_graph(g, root / "graph.json")
    return g


def test_crossview_backend_scores_indexes_and_reuses(tmp_path):
    from peng_geo.localisation import Query
    from peng_geo.references.store import ReferenceStore
    from peng_geo.retrieval import RetrievalError, get_backend
    pairs = colour_pairs(40, seed=7)
    train(small_cfg(epochs=3), pairs, None, tmp_path / "run", progress=False, log=None)
    weights = tmp_path / "run" / "model.safetensors"
    city = tmp_path / "city"
    g = _mini_city(city, pairs)
    store = ReferenceStore.create(city)
    be = get_backend("crossview", weights=str(weights))
    be.prepare(store)
    assert not be.index_reused and be.index_file.is_file() and be.index_file.parent == store.root / "crossview"
    prim = g.primary_indices()
    assert be.embeddings.shape == (len(prim), 8, 768) and be.valid.all()
    # a query showing location j's street view ranks node j's tile high
    j = int(prim[2])
    view, _ = pairs.street(j % len(pairs), pairs.sample(0, np.random.default_rng(0)), (640, 480))
    q = Query(image=view, heading_deg=45.0, id="q")
    s = be.score(q, None)
    assert list(s.nodes) == list(prim) and np.isfinite(s.scores).all() and not s.invalid.any()
    assert s.nodes[np.argmax(s.scores)] == j
    assert np.allclose(be.score_batch([q, q])[1].scores, s.scores, atol=1e-5)
    # the second back end reuses the index; other weights rebuild it; "all" nodes gives edge scores
    be2 = get_backend("crossview", weights=str(weights))
    be2.prepare(store)
    assert be2.index_reused and np.array_equal(be2.embeddings, be.embeddings)
    other = tmp_path / "other.safetensors"
    shutil.copy(tmp_path / "run" / "best.safetensors", other)
    torch.manual_seed(9)
    save_model(CrossViewModel(small_cfg().spec), other)
    be3 = get_backend("crossview", weights=str(other), index_path=str(be.index_file))
    be3.prepare(store)
    assert not be3.index_reused and not np.array_equal(be3.embeddings, be.embeddings)
    be4 = get_backend("crossview", weights=str(weights), nodes="all")
    be4.prepare(store)
    s4 = be4.score(q, None)
    assert len(s4.edge_scores) == len(g.edges) and be4.embeddings.shape[0] == g.num_nodes
    with pytest.raises(RetrievalError, match="needs a checkpoint"):
        get_backend("crossview")
    with pytest.raises(RetrievalError, match=r"missing\.safetensors not found"):
        get_backend("crossview", weights=str(tmp_path / "missing.safetensors"))
    with pytest.raises(RetrievalError, match="unknown config key"):
        get_backend("crossview", weights=str(weights), colour="red")


def test_vigor_layout_loader(tmp_path):
    rng = np.random.default_rng(3)
    city = tmp_path / "VIGOR" / "NewYork"
    (city / "panorama").mkdir(parents=True)
    (city / "satellite").mkdir()
    lines = []
    for k in range(2):
        pano, sat = f"p{k},40.7{k},-73.9,.jpg", f"satellite_40.7{k}_-73.9{k}.png"
        cv2.imwrite(str(city / "panorama" / pano), rng.integers(0, 255, (64, 128, 3), dtype=np.uint8))
        cv2.imwrite(str(city / "satellite" / sat), rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
        lines.append(f"{pano} {sat} 1.5 -2.0 satellite_x.png 0 0")
    split = tmp_path / "VIGOR" / "splits" / "NewYork" / "same_area_balanced_train.txt"
    split.parent.mkdir(parents=True)
    split.write_text("\n".join(lines) + "\n")
    from peng_geo.crossview.data import VigorPairs
    pairs = VigorPairs(split)
    assert len(pairs) == 2 and pairs.positions.shape == (2, 2)
    assert np.linalg.norm(pairs.positions[1] - pairs.positions[0]) > 1000
    street, tile = pairs.pair(1, pairs.sample(1, np.random.default_rng(0)), SMALL)
    assert street.shape == (36, 48, 3) and tile.shape == (48, 48, 3)
    split.write_text(lines[0].replace("p0", "gone") + "\n")
    with pytest.raises(CrossViewError, match=r"line 1: panorama .*gone.* not found"):
        VigorPairs(split)


@pytest.mark.slow
def test_cli_trains_and_evaluates_on_the_tiny_city(tiny_dir, tmp_path, capsys):
    from peng_geo.cli import main
    out = tmp_path / "xv"
    argv = ["train-crossview", "--data", str(tiny_dir), "--out", str(out), "--small", "--image-size", "48",
            "--epochs", "1", "--batch-size", "16", "--lr", "3e-4", "--device", "cpu", "--quiet"]
    assert main(argv) == 0
    assert (out / "best.safetensors").is_file() and (out / "curves.png").is_file()
    assert main(argv) == 2                      # an existing run is not overwritten without --resume
    assert main(argv[:argv.index("--epochs") + 1] + ["2"] + argv[argv.index("--epochs") + 2:] + ["--resume"]) == 0
    history = json.loads((out / "history.json").read_text())
    assert [h["epoch"] for h in history] == [1, 2] and history[0]["val_n"] == 14
    ev = tmp_path / "ev"
    assert main(["train-crossview", "--eval-only", "--weights", str(out / "best.safetensors"), "--data",
                 str(tiny_dir), "--out", str(ev), "--device", "cpu"]) == 0
    result = json.loads((ev / "eval.json").read_text())
    assert result["pairs"]["n"] == 69 and result["queries"]["queries"] == 12
    assert 0 <= result["queries"]["recall@5"] <= 1 and result["queries"]["chance@1"] == pytest.approx(2 / 9)
    assert "queries (primary nodes)" in capsys.readouterr().out
