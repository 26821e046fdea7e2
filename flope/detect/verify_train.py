"""Training the second-stage verifier (:mod:`flope.detect.verify`): its samples, its loop, its threshold.

- :func:`build_verifier_samples`: the candidates of the student on training renders (at the
  verifier's ``candidate_conf``, raw masks), labelled by the evaluation's matching after the
  mask refinement (:func:`label_candidates`), with the centre head's targets.
- :func:`relabel_by_center`: the labels for a detector that takes its centres from the head.
- :func:`train_verifier`: BCE (plus the centre head's smooth-L1), AdamW, one-cycle schedule;
  flips, 90° turns and brightness, the head's targets carried through them by
  :func:`augment_crop_offsets`.
- :func:`tune_threshold`: the verifier's ``threshold`` by detection F1 on a validation render
  of the training plant.

``flope train verifier`` is the command (:func:`flope.detect.workflows.fit_verifier`).
Images are RGB uint8 (H, W, 3); boxes pixel-edge ``x1, y1, x2, y2`` (:class:`Detections`).
"""

from __future__ import annotations

import time

import numpy as np

from ..errors import TooFewSamplesError
from ..geometry.camera import REF_WIDTH_PX
from .types import Detections
from .verify import (N_FEATURES, FlowerVerifier, VerifierConfig, _to_tensor, _torch, crop_frames,
                     image_to_crop_center, make_net, verifier_crops, verifier_features)


def augment_crop_offsets(t, flip_x: bool, flip_y: bool, k: int, size: int):
    """Centre-head targets ``t`` (N, 2) ``(u, v)`` (crop-side units about crop pixel ``size / 2``)
    carried through ``x.flip(3)`` (``flip_x``), ``x.flip(2)`` (``flip_y``) and then
    ``torch.rot90(x, k, (2, 3))`` of the crops: a flip maps crop pixel ``c`` to ``size - 1 - c``."""
    torch = _torch()
    u, v = t[:, 0].clone(), t[:, 1].clone()
    if flip_x:
        u = -u - 1.0 / size
    if flip_y:
        v = -v - 1.0 / size
    for _ in range(int(k) % 4):   # rot90 on (2, 3): crop pixel (row r, col c) goes to (size - 1 - c, r)
        u, v = v, -u - 1.0 / size
    return torch.stack([u, v], 1)


def label_candidates(det: Detections, view, rule=None, success_px: float = 20.0, match_px: float = 60.0) -> np.ndarray:
    """Per detection of one view, the evaluation's verdict (:func:`flope.detect.evaluate.match_view`):
    1 success (true positive), 3 false (false positive or matched beyond ``success_px``), 2 neutral
    (on a flower the visibility rule ignores)."""
    from .evaluate import DETECTOR_EVAL_VISIBILITY, match_view

    return match_view(det, view, rule or DETECTOR_EVAL_VISIBILITY, success_px, match_px).det_state


def build_verifier_samples(datasets, detector, config: VerifierConfig = VerifierConfig(),
                           max_views: int | None = None, progress=None) -> dict:
    """Candidates of ``detector`` (a :class:`FlowerDetector`; run at ``config.candidate_conf``
    with raw masks) on every view of ``datasets`` (BOP paths or datasets; ``max_views`` each):
    ``{"X": (N, S, S, 4) uint8, "F": (N, 3) float32, "Y": (N,) bool, "T": (N, 2) float32}``. The
    label is the evaluation's verdict on the candidate *after* the mask refinement (as it will be
    reported); neutral candidates are left out. ``T``: the centre head's target, the true centre
    of the flower the evaluation matched the candidate to (:func:`image_to_crop_center`), NaN
    for a candidate matched to none; ``side``: each crop's side in pixels of the evaluation's
    1280 × 720 frame (for :func:`relabel_by_center`)."""
    from ._util import detector_settings, open_dataset, view_count
    from .evaluate import DETECTOR_EVAL_VISIBILITY, match_view

    X, F, Y, T, side = [], [], [], [], []
    rule = DETECTOR_EVAL_VISIBILITY
    with detector_settings(detector, conf=config.candidate_conf, mask_refine=False, verifier=None, mask_net=None):
        for ds in datasets:
            ds = open_dataset(ds)
            n = view_count(ds, max_views)
            for i in range(n):
                v = ds[i]
                d = detector.detect(v.rgb)
                if len(d):
                    vm = match_view(detector.refine(v.rgb, d), v, rule)
                    st = vm.det_state
                    k = np.flatnonzero(st != 2)
                    if len(k):
                        dd = d.select(k)
                        X.append(verifier_crops(v.rgb, dd.masks, dd.boxes, config.crop_size, config.crop_scale))
                        F.append(verifier_features(dd.boxes, dd.scores, dd.masks))
                        Y.append(st[k] == 1)
                        truth = np.full((len(d), 2), np.nan)
                        for gi, di in vm.pairs:
                            if vm.true[gi]:
                                truth[di] = vm.gts[gi].center_px
                        T.append(image_to_crop_center(dd.boxes, truth[k], config.crop_scale).astype(np.float32))
                        side.append((crop_frames(dd.boxes, config.crop_scale)[1] * REF_WIDTH_PX / d.image_size[1])
                                    .astype(np.float32))
                if progress is not None:
                    progress()
    S = config.crop_size
    return {"X": np.concatenate(X) if X else np.zeros((0, S, S, 4), np.uint8),
            "F": np.concatenate(F) if F else np.zeros((0, N_FEATURES), np.float32),
            "Y": np.concatenate(Y) if Y else np.zeros(0, bool),
            "T": np.concatenate(T) if T else np.zeros((0, 2), np.float32),
            "side": np.concatenate(side) if side else np.zeros(0, np.float32)}


def relabel_by_center(samples: dict, net, config: VerifierConfig, success_px: float = 20.0,
                      batch: int = 2048) -> tuple[dict, dict]:
    """The samples relabelled for a detector that takes its centres from the centre head: a
    candidate is a success when it was matched to a true flower and ``net``'s centre lies within
    ``success_px`` of that flower's centre (pixels of the 1280 × 720 frame), whatever its mask's
    centre did. Returns ``(samples with the new "Y", {"gained", "lost", "successes"})``."""
    T = np.asarray(samples["T"], np.float64)
    ver = FlowerVerifier(net, config)         # PyTorch, eval mode, no gradients
    off = [ver.predict_prepared(np.asarray(samples["X"][i:i + batch], np.uint8),
                                np.asarray(samples["F"][i:i + batch], np.float32))[1] for i in range(0, len(T), batch)]
    off = np.concatenate(off) if off else np.zeros((0, 2))
    err = np.linalg.norm(off - T, axis=1) * np.asarray(samples["side"], np.float64)
    y_old = np.asarray(samples["Y"], bool)
    y = ~np.isnan(T[:, 0]) & (np.nan_to_num(err, nan=np.inf) <= success_px)
    return {**samples, "Y": y}, {"gained": int((y & ~y_old).sum()), "lost": int((y_old & ~y).sum()),
                                 "successes": int(y.sum())}


def train_verifier(samples: dict, config: VerifierConfig = VerifierConfig(), epochs: int = 12, batch: int = 256,
                   lr: float = 2e-3, seed: int = 0, threads: int | None = None, log=print):
    """Train :func:`make_net` on ``samples`` (:func:`build_verifier_samples`) with BCE, AdamW and
    a one-cycle schedule; augmentation: flips, 90° turns (a flower is radially symmetric) and
    brightness. With ``config.center_head``, plus ``config.center_weight`` × a smooth-L1 loss (in
    crop pixels) of the centre offsets of the candidates matched to a true flower (``samples["T"]``,
    carried through the same flips and turns). Returns the network in eval mode."""
    torch = _torch()
    if threads:
        torch.set_num_threads(int(threads))
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    Y = torch.from_numpy(np.asarray(samples["Y"], np.float32))
    if len(Y) == 0 or bool((Y == Y[0]).all()):
        raise TooFewSamplesError(f"verifier samples need both successful and false candidates, got {len(Y)} "
                                 f"candidates, {int(Y.sum())} successful")
    X = _to_tensor(np.asarray(samples["X"], np.uint8))
    Fe = torch.from_numpy(np.asarray(samples["F"], np.float32))
    head = bool(config.center_head)
    if head:
        if "T" not in samples or len(samples["T"]) != len(Y):
            raise ValueError("a centre head needs the samples' centre targets T (build_verifier_samples)")
        T_all = np.asarray(samples["T"], np.float32)
        Tt = torch.from_numpy(np.nan_to_num(T_all, nan=0.0))
        Mt = torch.from_numpy(~np.isnan(T_all[:, 0]))
    S = float(config.crop_size)
    net = make_net(config.width, head)
    opt = torch.optim.AdamW(net.parameters(), lr, weight_decay=1e-4)
    steps = epochs * ((len(Y) + batch - 1) // batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=steps)
    lossf = torch.nn.BCEWithLogitsLoss()
    for ep in range(epochs):
        net.train()
        perm = torch.from_numpy(rng.permutation(len(Y)))
        t0, total = time.perf_counter(), 0.0
        for i in range(0, len(Y), batch):
            idx = perm[i:i + batch]
            x = X[idx]
            fx, fy = bool(rng.random() < 0.5), bool(rng.random() < 0.5)
            if fx:
                x = x.flip(3)
            if fy:
                x = x.flip(2)
            k = int(rng.integers(4))
            x = torch.rot90(x, k, (2, 3))
            gain = torch.from_numpy(rng.uniform(0.8, 1.2, (len(x), 1, 1, 1)).astype(np.float32))
            x = torch.cat([(x[:, :3] * gain).clamp_(0, 1), x[:, 3:]], 1)
            if head:
                logit, off = net(x, Fe[idx])
                loss = lossf(logit, Y[idx])
                m = Mt[idx]
                if bool(m.any()):
                    t = augment_crop_offsets(Tt[idx], fx, fy, k, int(S))
                    loss = loss + float(config.center_weight) * torch.nn.functional.smooth_l1_loss(off[m] * S, t[m] * S)
            else:
                loss = lossf(net(x, Fe[idx]), Y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
        if log:
            log(f"verifier epoch {ep + 1}/{epochs}: loss {total / len(Y):.4f} ({time.perf_counter() - t0:.0f} s)")
    return net.eval()


def tune_threshold(dataset, detector, verifier: "FlowerVerifier", thresholds=tuple(np.round(np.arange(0.05, 0.951, 0.05), 2)),
                   max_views: int | None = None, rule=None, progress=None, use_centers: bool = True) -> dict:
    """The verifier's ``threshold`` by detection F1 (success rate and precision, the evaluation's
    matching after the mask refinement) on ``dataset`` — a validation render of the *training*
    plant, never the held-out test plant. The network runs once per view at the verifier's
    ``candidate_conf`` with raw masks; the verifier scores those (as in ``detect``), each threshold
    keeps its share, refined, with the centre head's centres when it has one (and ``use_centers``). Returns ``{"best_threshold", "by_threshold": {t: {success_rate,
    precision, f1}}, "student_only": the same rates for the student's own score threshold,
    "views"}``."""
    from ._util import detector_settings, open_dataset, view_count
    from .evaluate import DETECTOR_EVAL_VISIBILITY

    rule = rule or DETECTOR_EVAL_VISIBILITY
    ds = open_dataset(dataset)
    n = view_count(ds, max_views)
    conf0, refine0 = detector.conf, detector.mask_refine
    counts = {float(t): [0, 0] for t in thresholds}   # successes (tp), false detections (fp)
    base, n_true = [0, 0], 0

    def add(c, det, view):
        if len(det):
            st = label_candidates(det, view, rule)
            c[0] += int((st == 1).sum())
            c[1] += int((st == 3).sum())

    with detector_settings(detector, conf=verifier.config.candidate_conf, mask_refine=False, verifier=None,
                           mask_net=None):
        for i in range(n):
            v = ds[i]
            h, w = v.rgb.shape[:2]
            n_true += sum(rule.is_true(g, h, w) for g in v.gts)
            raw = detector.detect(v.rgb)
            if len(raw):
                p, centers = verifier.predict(v.rgb, raw)
                refined = detector.refine(v.rgb, raw) if refine0 else raw
                add(base, refined.select(np.flatnonzero(refined.scores > conf0)), v)
                if centers is not None and use_centers:
                    refined = Detections(refined.boxes, refined.scores, centers, refined.masks, refined.image_size)
                for t, c in counts.items():
                    add(c, refined.select(np.flatnonzero(p >= t)), v)
            if progress is not None:
                progress()

    def rates(tp, fp):
        sr, pr = tp / max(n_true, 1), tp / max(tp + fp, 1)
        return {"success_rate": sr, "precision": pr, "f1": 2 * sr * pr / (sr + pr) if sr + pr > 0 else 0.0}

    by = {t: rates(*c) for t, c in counts.items()}
    best = max(by, key=lambda t: by[t]["f1"])
    return {"best_threshold": best, "by_threshold": by, "student_only": rates(*base), "views": n, "true_flowers": n_true}
