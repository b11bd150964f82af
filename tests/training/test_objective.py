"""The training objective of a step (``step_losses``) against a hand-computed weighted sum of
the four terms, zeroing each weight in turn, on one process and on two gloo processes."""
from __future__ import annotations

import copy
import os
import tempfile

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from mmstn_runtime.core.model import GeometryImageModel
from mmstn_runtime.core.stn import MorphableSTN
from mmstn_runtime.learning.config import merge_config
from mmstn_runtime.learning.objective import TERM_NAMES, step_losses
from tests.runtime.fixture_model import write_fixture_model

B, SIZE = 4, 40
#: distinct weights, so that a swapped pair of weights changes the sum, each term a visible part
#: of the total
WEIGHTS = {"original": {"landmark": 0.01, "prior": 10.0, "symmetry": 2e-5, "siamese": 5e-6},
           "mean": {"landmark": 0.01, "prior": 10.0, "symmetry": 2e4, "siamese": 5e3}}


class TinyLocaliser(torch.nn.Module):
    """theta = bias + W · (per-channel image mean): no BatchNorm, so one process and two agree."""

    def __init__(self, n_params: int):
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.lin = torch.nn.Linear(3, n_params)
        with torch.no_grad():
            self.lin.weight.copy_(0.05 * torch.randn(n_params, 3, generator=g))
            bias = torch.zeros(n_params)
            bias[:3] = torch.tensor([0.1, -0.6, 0.05])  # a yawed, asymmetric pose
            bias[3:5] = torch.tensor([SIZE / 2 + 6.0, SIZE / 2 - 0.5])  # partly out of frame
            bias[5] = np.log(1.0 * SIZE / 140.0)
            bias[6:] = torch.tensor([0.8, -0.5])[: n_params - 6]
            self.lin.bias.copy_(bias)

    def forward(self, images):
        return self.lin(images.mean((2, 3)))


def _batch(seed=0):
    """B images then their B horizontal flips, with landmarks and unequal confidences."""
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(B, 3, SIZE, SIZE, generator=g)
    lms = SIZE * torch.rand(B, 68, 2, generator=g)
    conf = (torch.rand(B, 68, generator=g) > 0.2).float() * (0.5 + torch.rand(B, 68, generator=g))
    flipped = lms.clone()
    flipped[..., 0] = SIZE - 1 - flipped[..., 0]
    return {"n": B, "images": torch.cat([images, images.flip(-1)]),
            "landmarks": torch.cat([lms, flipped]), "confidence": torch.cat([conf, conf])}


def _half(batch, rank, world):
    """This rank's share: its B / world images followed by their flips."""
    b = batch["n"] // world
    idx = list(range(rank * b, (rank + 1) * b)) + list(range(B + rank * b, B + (rank + 1) * b))
    return {"n": b, **{k: v[idx] for k, v in batch.items() if k != "n"}}


def _cfg(model_path, weights, normalisation):
    return merge_config({"model": {"path": model_path},
                         "loss": {"normalisation": normalisation, **weights}})


def hand_terms(stn, localiser, batch):
    """The four terms by their formulas in numpy (float64), from the STN output."""
    out = stn(batch["images"], localiser(batch["images"]), batch.get("image_mask"))
    t = out.texture.detach().double().numpy()
    m = out.mask.detach().double().numpy()
    lm = out.landmarks.detach().double().numpy()
    avail = stn.landmark_available.numpy()
    c = batch["confidence"].double().numpy() * avail[None]
    y = batch["landmarks"].double().numpy()
    landmark = float((c * ((lm - y) ** 2).sum(-1)).sum())
    prior = float((out.theta[:, 6:].detach().double().numpy() ** 2).sum())
    X = 255.0 * t
    both = m * m[..., ::-1]
    symmetry = 0.5 * float((((X - X[..., ::-1]) * both) ** 2).sum())
    n = batch["n"]
    siamese = float((((X[:n] - X[n:]) * m[:n] * m[n:]) ** 2).sum())
    C = t.shape[1]
    sym_mean = float((((t - t[..., ::-1]) * both) ** 2).sum() / (C * m.sum()))
    si_mean = float((((t[:n] - t[n:]) * m[:n] * m[n:]) ** 2).sum() / (C * m.sum()))
    return {"original": dict(landmark=landmark, prior=prior, symmetry=symmetry, siamese=siamese),
            "mean": dict(landmark=landmark, prior=prior, symmetry=sym_mean, siamese=si_mean)}


def _weight_sets(normalisation):
    w = WEIGHTS[normalisation]
    yield "all", dict(w)
    for k in TERM_NAMES:
        yield f"no-{k}", {**w, k: 0.0}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    path = str(write_fixture_model(tmp_path_factory.mktemp("obj") / "m.h5", 20, 24, 2))
    model = GeometryImageModel.from_file(path, dtype=torch.float64)
    stn = MorphableSTN(model, None, "ibug68", "normals")
    return path, stn, TinyLocaliser(model.n_params).double()


@pytest.mark.parametrize("normalisation", ["original", "mean"])
def test_step_losses_is_the_weighted_sum(setup, normalisation):
    path, stn, loc = setup
    batch = _batch()
    batch["images"] = batch["images"].double()
    terms = hand_terms(stn, loc, batch)[normalisation]
    mask = stn(batch["images"], loc(batch["images"])).mask
    assert 0 < float(mask.mean()) < 0.9 and all(v > 0 for v in terms.values()), terms
    totals = {}
    for name, w in _weight_sets(normalisation):
        loss, got, weights = step_losses(stn, loc, batch, _cfg(path, w, normalisation), 1)
        expect = sum(w[k] * terms[k] for k in TERM_NAMES)
        assert float(loss.detach()) == pytest.approx(expect, rel=1e-9), name
        np.testing.assert_allclose(got.numpy(), [terms[k] for k in TERM_NAMES], rtol=1e-9)
        np.testing.assert_allclose(weights.numpy(), [w[k] for k in TERM_NAMES])
        totals[name] = float(loss.detach())
    # each term moves the total by a visible amount (no term is negligible in this test)
    for k in TERM_NAMES:
        assert totals["all"] - totals[f"no-{k}"] > 1e-3 * totals["all"], k


def _ddp_worker(rank, world, init_file, path, normalisation, out_file):
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        torch.set_num_threads(1)
        model = GeometryImageModel.from_file(path, dtype=torch.float64)
        stn = MorphableSTN(model, None, "ibug68", "normals")
        loc = TinyLocaliser(model.n_params).double()
        ddp = torch.nn.parallel.DistributedDataParallel(loc)
        batch = _batch()
        batch["images"] = batch["images"].double()
        part = _half(batch, rank, world)
        results = {}
        for name, w in _weight_sets(normalisation):
            loss, terms, _ = step_losses(stn, ddp, part, _cfg(path, w, normalisation), world)
            ddp.zero_grad()
            loss.backward()  # DDP averages the gradients over the ranks
            mean_loss = loss.detach().clone()
            dist.all_reduce(mean_loss)
            results[name] = {"loss": float(mean_loss) / world, "terms": terms.numpy(),
                             "grad": torch.cat([p.grad.reshape(-1) for p in loc.parameters()]).numpy()}
        if rank == 0:
            torch.save(results, out_file)
    finally:
        dist.destroy_process_group()


@pytest.mark.parametrize("normalisation", ["original", "mean"])
def test_two_processes_match_one(setup, normalisation):
    """Two gloo ranks with half the batch each: the averaged loss, the global terms and the
    averaged gradient equal one process on the whole batch, for every weight set."""
    path, stn, _ = setup
    with tempfile.TemporaryDirectory() as tmp:
        out_file = os.path.join(tmp, "ddp.pt")
        mp.spawn(_ddp_worker, args=(2, os.path.join(tmp, "init"), path, normalisation, out_file),
                 nprocs=2, join=True)
        ddp = torch.load(out_file, weights_only=False)
    batch = _batch()
    batch["images"] = batch["images"].double()
    terms = hand_terms(stn, TinyLocaliser(stn.model.n_params).double(), batch)[normalisation]
    for name, w in _weight_sets(normalisation):
        loc = copy.deepcopy(TinyLocaliser(stn.model.n_params).double())
        loss, got, _ = step_losses(stn, loc, batch, _cfg(path, w, normalisation), 1)
        loss.backward()
        grad = torch.cat([p.grad.reshape(-1) for p in loc.parameters()]).numpy()
        assert ddp[name]["loss"] == pytest.approx(sum(w[k] * terms[k] for k in TERM_NAMES), rel=1e-9)
        np.testing.assert_allclose(ddp[name]["terms"], got.numpy(), rtol=1e-9)
        np.testing.assert_allclose(ddp[name]["grad"], grad, rtol=1e-7, atol=1e-9 * np.abs(grad).max())


def test_balance_warning_for_mean_at_the_paper_weights():
    """"mean" with 1e-4 image weights trains on landmark + prior only: warned, naming the
    keys; "original", or "mean" with weights of the original's balance, is not."""
    from mmstn_runtime.learning.config import DEFAULT_CONFIG
    from mmstn_runtime.learning.objective import balance_warning

    lc = dict(DEFAULT_CONFIG["loss"])
    assert lc["normalisation"] == "original" and balance_warning(lc) is None
    lc["normalisation"] = "mean"
    msg = balance_warning(lc)
    assert msg.startswith('loss.normalisation = "mean" with loss.siamese = 0.0001 and '
                          'loss.symmetry = 0.0001: ') and "\n" not in msg
    lc.update(siamese=1.6e7)
    assert balance_warning(lc).startswith('loss.normalisation = "mean" with loss.symmetry = 0.0001: ')
    lc.update(symmetry=7.8e6)
    assert balance_warning(lc) is None
    lc.update(siamese=0.0, symmetry=0.0)  # image losses switched off on purpose
    assert balance_warning(lc) is None


@pytest.mark.parametrize("normalisation", ["original", "mean"])
def test_padding_of_the_crops_is_not_in_the_image_terms(setup, normalisation):
    """batch["image_mask"] (a crop's padding = 0, mirrored in the flips) reaches the STN's
    mask: the image terms are those of the texels on photo content only."""
    path, stn, loc = setup
    batch = _batch()
    batch["images"] = batch["images"].double()
    content = torch.ones(B, 1, SIZE, SIZE, dtype=torch.float64)
    content[..., :, :15] = 0  # the originals' left 15 columns are padding
    batch["image_mask"] = torch.cat([content, content.flip(-1)])
    batch["images"] = batch["images"] * batch["image_mask"]
    cfg = _cfg(path, WEIGHTS[normalisation], normalisation)
    _, got, _ = step_losses(stn, loc, batch, cfg, 1)
    want = hand_terms(stn, loc, batch)[normalisation]
    np.testing.assert_allclose(got.numpy(), [want[k] for k in TERM_NAMES], rtol=1e-9)
    unmasked = hand_terms(stn, loc, {k: v for k, v in batch.items() if k != "image_mask"})[normalisation]
    for k in ("symmetry", "siamese"):
        assert want[k] < 0.9 * unmasked[k], k  # the padded texels are gone
    assert want["landmark"] == unmasked["landmark"]


class _Recorder:
    """The STN, keeping its last output's texture gradient."""

    def __init__(self, stn):
        self.stn, self.landmark_available = stn, stn.landmark_available

    def __call__(self, *args):
        self.out = self.stn(*args)
        self.out.texture.retain_grad()
        return self.out


@pytest.mark.parametrize("sign", ["true", "original"])
def test_siamese_sign_reaches_the_texture_gradient(setup, sign):
    """loss.siamese_sign, through step_losses: the gradient on the STN's texture (0-255 units)
    is the transcribed ``vl_nnsiamese.m`` backward on the images; on their flips the same
    ("original") or its negative ("true"). The loss value does not depend on it."""
    from tests.runtime.test_losses import _from_matlab, _to_matlab, matlab_siamese_backward

    path, stn, loc = setup
    batch = _batch()
    batch["images"] = batch["images"].double()
    w = {"landmark": 0.0, "prior": 0.0, "symmetry": 0.0, "siamese": 5e-6}
    cfg = merge_config({"model": {"path": path}, "loss": {**w, "siamese_sign": sign}})
    rec = _Recorder(stn)
    loss, got, _ = step_losses(rec, loc, batch, cfg, 1)
    loss.backward()
    loc.zero_grad(set_to_none=True)
    tex, mask = rec.out.texture, rec.out.mask
    assert torch.equal((tex != 0).all(1, keepdim=True), mask.bool())  # the original's mask is ours
    ours = tex.grad.numpy() / 255.0
    ref = _from_matlab(matlab_siamese_backward(_to_matlab(tex), w["siamese"]))
    tol = 1e-12 * np.abs(ref).max()
    np.testing.assert_allclose(ours[:B], ref[:B], rtol=1e-10, atol=tol)
    np.testing.assert_allclose(ours[B:], ref[B:] if sign == "original" else -ref[B:],
                               rtol=1e-10, atol=tol)
    assert np.abs(ref[B:]).max() > 0
    want = w["siamese"] * hand_terms(stn, loc, batch)["original"]["siamese"]
    assert float(loss.detach()) == pytest.approx(want, rel=1e-9)


@pytest.mark.parametrize("normalisation", ["original", "mean"])
def test_zero_image_weights_skip_the_texture_with_the_same_loss_and_gradient(setup, normalisation,
                                                                            monkeypatch):
    """Every 300-W recipe weighs the Siamese and symmetry terms 0: step_losses then asks the
    STN for the landmarks alone (no texture, mask or their backward); the loss and the
    localiser's gradient equal the full computation's (measured equal to 1e-16 relative; bound
    1e-12), the two image terms are reported as 0, and the STN's forward is not called."""
    path, stn, loc = setup
    batch = _batch(3)
    batch["images"] = batch["images"].double()
    cfg = _cfg(path, {**WEIGHTS[normalisation], "siamese": 0.0, "symmetry": 0.0}, normalisation)
    results = {}
    for mode in ("always", "weighted"):
        calls = []
        forward = type(stn).forward
        monkeypatch.setattr(type(stn), "forward", lambda self, *a, **k: calls.append(1) or forward(self, *a, **k))
        loc.zero_grad()
        loss, terms, _ = step_losses(stn, loc, batch, cfg, 1, image_terms=mode)
        loss.backward()
        monkeypatch.undo()
        results[mode] = (float(loss.detach()), terms.numpy(), [p.grad.clone() for p in loc.parameters()], len(calls))
    (l_full, t_full, g_full, n_full), (l_fast, t_fast, g_fast, n_fast) = results["always"], results["weighted"]
    assert n_full == 1 and n_fast == 0
    assert l_fast == pytest.approx(l_full, rel=1e-12)
    np.testing.assert_allclose(t_fast[:2], t_full[:2], rtol=1e-12)
    assert t_full[2] > 0 and t_full[3] > 0 and t_fast[2] == 0 and t_fast[3] == 0
    for a, b in zip(g_fast, g_full):
        assert (a - b).abs().max() <= 1e-12 * b.abs().max()
