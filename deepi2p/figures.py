"""Figures in the paper's style, written as PNG files.

- :func:`classification_figure`: frustum classification (Fig. 5 colours):
  green = inside, predicted inside; yellow = inside, predicted outside;
  red = outside, predicted inside; blue = outside, predicted outside. Left the
  image with the points that truly project into it, right a bird's-eye view
  (camera x-z plane) of every point.
- :func:`error_histograms`: RTE / RRE histograms per solver (Fig. 4).
- :func:`yaw_error_histogram`: the signed heading error per solver over
  (-180, 180] deg: whether failures are 180-degree flips or scattered.
- :func:`accuracy_by_yaw`: frustum accuracy and success binned by the true yaw.
- :func:`iterations_figure`: the inverse-projection solver's iterations (Fig. 3):
  the cost of every init per LM iteration, the chosen init's errors, and its
  camera centre moving over the bird's-eye view of the labelled points.
- :func:`projection_figure`: a scan projected into its image with a pose,
  coloured by depth (``deepi2p register``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .geometry import invert, project_points_masked, registration_errors, transform_points

FIG5_COLOURS = {
    "true_inside": (0.0, 0.75, 0.0),
    "missed_inside": (1.0, 0.85, 0.0),
    "false_inside": (0.9, 0.0, 0.0),
    "true_outside": (0.1, 0.3, 1.0),
}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _image_hwc(image: torch.Tensor) -> np.ndarray:
    return image.detach().cpu().permute(1, 2, 0).clamp(0, 1).numpy()


def classification_figure(
    image: torch.Tensor,
    points: torch.Tensor,
    G_gt: torch.Tensor,
    K: torch.Tensor,
    frustum_label: torch.Tensor,
    frustum_pred: torch.Tensor,
    path: str | Path,
    title: str = "",
) -> Path:
    """Fig. 5 for one sample: ``image (3, H, W)``, ``points (N, 3)`` in the cloud
    frame, ``G_gt (4, 4)``, ``K (3, 3)``, ground truth and predicted inside masks ``(N,)``."""
    plt = _pyplot()
    label = frustum_label.bool().cpu()
    pred = frustum_pred.bool().cpu()
    cam = transform_points(G_gt.double().cpu(), points.double().cpu())
    uv, _ = project_points_masked(cam, K.double().cpu())
    classes = {
        "true_inside": label & pred,
        "missed_inside": label & ~pred,
        "false_inside": ~label & pred,
        "true_outside": ~label & ~pred,
    }
    fig, (ax_img, ax_bev) = plt.subplots(1, 2, figsize=(14, 4), gridspec_kw={"width_ratios": [2.2, 1]})
    ax_img.imshow(_image_hwc(image))
    for name in ("true_inside", "missed_inside"):
        mask = classes[name].numpy()
        ax_img.scatter(uv[mask, 0], uv[mask, 1], s=1, c=[FIG5_COLOURS[name]], label=name.replace("_", " "))
    ax_img.set_axis_off()
    ax_img.set_title(title or "frustum classification")
    for name, mask in classes.items():
        mask = mask.numpy()
        ax_bev.scatter(
            cam[mask, 0], cam[mask, 2], s=0.5, c=[FIG5_COLOURS[name]], label=f"{name.replace('_', ' ')} ({mask.sum()})"
        )
    ax_bev.set_aspect("equal")
    ax_bev.set_xlabel("camera x (m)")
    ax_bev.set_ylabel("camera z (m)")
    ax_bev.legend(fontsize=7, markerscale=8, loc="upper right")
    return _save(fig, path)


def error_histograms(errors: dict[str, dict[str, np.ndarray]], path: str | Path, bins: int = 30) -> Path:
    """Fig. 4: RTE and RRE histograms; ``errors[solver] = {"rte": (n,), "rre": (n,)}``.

    Failed solves (infinite errors) are counted in the last bin, not dropped."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
    for ax, key, unit, top in ((axes[0], "rte", "m", 10.0), (axes[1], "rre", "deg", 30.0)):
        for solver, values in errors.items():
            values = np.nan_to_num(np.asarray(values[key], dtype=np.float64), nan=np.inf)
            ax.hist(np.minimum(values, top), bins=bins, range=(0, top), histtype="step", linewidth=1.5, label=solver)
        ax.set_xlabel(f"{key.upper()} ({unit}, last bin >= {top:g})")
        ax.set_ylabel("pairs")
        ax.legend(fontsize=7)
    return _save(fig, path)


def iterations_figure(
    trace, points: torch.Tensor, labels: torch.Tensor, G_gt: torch.Tensor | None, path: str | Path, title: str = ""
) -> Path:
    """Fig. 3 for one pair: ``trace`` from :meth:`InverseProjectionSolver.trace`,
    ``points (N, 3)`` in the cloud frame, the ``labels (N,)`` the solver was given
    (bool, probability of inside, or grid cells with -1 outside) and, if known,
    ``G_gt (4, 4)``.

    Left: cost of every init per iteration, stage after stage (the chosen init
    bold). Middle: RTE / RRE of the chosen init per iteration (with ``G_gt``).
    Right: bird's-eye view (cloud x-z) of the points labelled inside (green) and
    outside (grey), the start of every init, the chosen init's camera centre
    per iteration, and the ground-truth camera."""
    plt = _pyplot()
    if labels.is_floating_point():
        inside = labels > 0.5
    else:  # bool frustum labels, or long grid cells (-1 outside)
        inside = labels.bool() if labels.dtype == torch.bool else labels >= 0
    inside = inside.cpu().numpy()
    xyz = points.detach().double().cpu().numpy()
    panels = 3 if G_gt is not None else 2
    fig, axes = plt.subplots(1, panels, figsize=(5.2 * panels, 4.2))
    ax_cost, ax_bev = axes[0], axes[-1]
    offset, path_poses = 0, []
    for k, stage in enumerate(trace.stages):
        cost = stage.cost.cpu().numpy().clip(1e-3, None)
        steps = np.arange(offset, offset + len(cost))
        ax_cost.plot(steps, cost, color="0.7", linewidth=0.6)
        if stage.chosen is not None:  # None: the final pose is not from this stage
            ax_cost.plot(steps, cost[:, stage.chosen], color=f"C{k}", linewidth=2, label=stage.name)
            path_poses.append(stage.poses[:, stage.chosen].cpu())
        if k:
            ax_cost.axvline(offset - 0.5, color="0.3", linestyle=":", linewidth=0.8)
        offset += len(cost)
    ax_cost.set_yscale("log")
    ax_cost.set_xlabel("LM iteration (stage after stage)")
    ax_cost.set_ylabel("cost (Ceres units, floor 1e-3)")
    ax_cost.set_title(title or f"{trace.stages[0].cost.shape[1]} inits")
    ax_cost.legend(fontsize=7)
    chosen = torch.cat(path_poses).double()
    if G_gt is not None:
        errors = registration_errors(chosen, G_gt.double().cpu().expand_as(chosen))
        ax_err = axes[1]
        ax_err.plot(errors["rte"].numpy(), color="C0", label="RTE (m)")
        ax_err.plot(errors["rre"].numpy(), color="C3", label="RRE (deg)")
        ax_err.axhline(2.0, color="C0", linestyle="--", linewidth=0.8)
        ax_err.axhline(5.0, color="C3", linestyle="--", linewidth=0.8)
        ax_err.set_ylim(0, max(6.0, 1.1 * float(torch.cat([errors["rte"], errors["rre"]]).clamp_max(60).max())))
        ax_err.set_xlabel("LM iteration of the chosen init")
        ax_err.set_title("errors (dashed: success thresholds)")
        ax_err.legend(fontsize=7)

    def centre_and_axis(G: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        # the camera centre in the cloud frame, and the optical axis there
        return invert(G)[..., :3, 3].numpy(), G[..., 2, :3].numpy()

    ax_bev.scatter(xyz[~inside, 0], xyz[~inside, 2], s=0.3, c="0.75")
    ax_bev.scatter(xyz[inside, 0], xyz[inside, 2], s=0.6, c=[FIG5_COLOURS["true_inside"]], label="labelled inside")
    starts, _ = centre_and_axis(trace.stages[0].poses[0].double().cpu())
    ax_bev.scatter(starts[:, 0], starts[:, 2], marker="x", s=12, c="0.4", linewidths=0.8, label="init starts")
    centres, axis = centre_and_axis(chosen)
    ax_bev.plot(centres[:, 0], centres[:, 2], "-o", color="C1", markersize=2.5, linewidth=1.2, label="chosen init")
    ax_bev.quiver(centres[-1, 0], centres[-1, 2], axis[-1, 0], axis[-1, 2], color="C1", scale=12)
    if G_gt is not None:
        gt_centre, gt_axis = centre_and_axis(G_gt.double().cpu())
        ax_bev.scatter([gt_centre[0]], [gt_centre[2]], marker="*", s=90, c="k", zorder=5, label="ground truth")
        ax_bev.quiver(gt_centre[0], gt_centre[2], gt_axis[0], gt_axis[2], color="k", scale=12)
    # the cameras' neighbourhood: every start, the path and the truth, plus a margin
    seen = [starts[:, [0, 2]], centres[:, [0, 2]]] + ([gt_centre[None, [0, 2]]] if G_gt is not None else [])
    seen = np.concatenate(seen)
    low, high = seen.min(0), seen.max(0)
    pad = 0.25 * (high - low).max() + 5.0
    ax_bev.set_xlim(low[0] - pad, high[0] + pad)
    ax_bev.set_ylim(low[1] - pad, high[1] + pad)
    ax_bev.set_aspect("equal")
    ax_bev.set_xlabel("cloud x (m)")
    ax_bev.set_ylabel("cloud z (m)")
    ax_bev.legend(fontsize=7, loc="upper right")
    return _save(fig, path)


def solver_iterations_figure(
    solvers, batch: dict, labels: dict[str, torch.Tensor], path: str | Path, title: str = ""
) -> Path | None:
    """:func:`iterations_figure` of the first item of ``batch`` with the first of
    ``solvers`` that can trace its iterations (``None`` if none can); ``labels``
    are the ``(B, N)`` labels the solvers were given, by label kind."""
    solver = next((s for s in solvers if callable(getattr(s, "trace", None)) and s.label_kind in labels), None)
    if solver is None:
        return None
    image_size = tuple(batch["image"].shape[-2:])
    points, K = batch["points"][0].cpu(), batch["K"][0].cpu()
    given = labels[solver.label_kind][0].cpu()
    trace = solver.trace(points, given, K, image_size)
    G_gt = batch["G_gt"][0].cpu() if "G_gt" in batch else None
    return iterations_figure(trace, points, given, G_gt, path, title=title or f"{solver.name}: LM iterations")


# More points than this in view (a dense map) are thinned evenly: the figure
# looks the same, and drawing millions of markers takes minutes.
MAX_DRAWN_POINTS = 100_000


def projection_figure(
    image: torch.Tensor, points: torch.Tensor, G: torch.Tensor, K: torch.Tensor, path: str | Path, title: str = ""
) -> Path:
    """``points (N, 3)`` seen through pose ``G (4, 4)`` and ``K (3, 3)`` on ``image (3, H, W)``, coloured by depth
    (at most :data:`MAX_DRAWN_POINTS` of those in view drawn)."""
    plt = _pyplot()
    cam = transform_points(G.double().cpu(), points.double().cpu())
    uv, front = project_points_masked(cam, K.double().cpu())
    H, W = image.shape[-2:]
    keep = (front & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)).numpy()
    in_view = int(keep.sum())
    # numpy, not tensors: matplotlib would iterate a tensor element by element
    uv, depth = uv.numpy()[keep], cam[:, 2].numpy()[keep]
    if in_view > MAX_DRAWN_POINTS:
        drawn = np.linspace(0, in_view - 1, MAX_DRAWN_POINTS).astype(np.int64)
        uv, depth = uv[drawn], depth[drawn]
    fig, ax = plt.subplots(figsize=(12, 12 * H / W + 0.6))
    ax.imshow(_image_hwc(image))
    scatter = ax.scatter(
        uv[:, 0], uv[:, 1], s=1.5, c=depth, cmap="jet", vmin=0, vmax=float(np.percentile(depth, 95)) if in_view else 1
    )
    fig.colorbar(scatter, ax=ax, fraction=0.02, label="depth (m)")
    ax.set_axis_off()
    ax.set_title(title or f"{in_view} points in the image")
    return _save(fig, path)


def yaw_error_histogram(yaw_errors: dict[str, np.ndarray], path: str | Path, bins: int = 72) -> Path:
    """The signed heading error (deg) per solver, ``yaw_errors[solver] = (n,)``
    in (-180, 180], in 5-degree bins over the whole circle: a peak at +-180
    is a camera turned round (the view along the street the other way), a
    flat floor scattered failures."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for solver, values in yaw_errors.items():
        ax.hist(
            np.asarray(values, dtype=np.float64),
            bins=bins,
            range=(-180, 180),
            histtype="step",
            linewidth=1.5,
            label=solver,
        )
    ax.set_yscale("log")
    ax.set_xticks(np.arange(-180, 181, 45))
    ax.set_xlabel("heading error (deg, signed)")
    ax.set_ylabel("pairs")
    ax.legend(fontsize=7)
    return _save(fig, path)


def accuracy_by_yaw(
    true_yaw: np.ndarray, accuracy: np.ndarray, success: dict[str, np.ndarray], path: str | Path, bins: int = 12
) -> Path:
    """Frustum accuracy (mean per pair) and each solver's success rate binned
    by the true heading ``true_yaw (n,)`` (deg, (-180, 180]); ``accuracy (n,)``
    per pair, ``success[solver] = (n,)`` bool. Each bin's pair count is printed
    under it."""
    plt = _pyplot()
    true_yaw = np.asarray(true_yaw, dtype=np.float64)
    edges = np.linspace(-180, 180, bins + 1)
    index = np.clip(np.digitize(true_yaw, edges) - 1, 0, bins - 1)
    centres = (edges[:-1] + edges[1:]) / 2
    counts = np.bincount(index, minlength=bins)

    def binned(values: np.ndarray) -> np.ndarray:
        sums = np.bincount(index, weights=np.asarray(values, dtype=np.float64), minlength=bins)
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    top.plot(centres, 100 * binned(accuracy), "o-")
    top.set_ylabel("frustum accuracy (%)")
    for solver, values in success.items():
        bottom.plot(centres, 100 * binned(values), "o-", label=solver)
    bottom.set_ylabel("success (%)")
    bottom.set_ylim(-5, 105)
    bottom.set_xticks(edges[::2])
    bottom.set_xlabel("true heading (deg; pairs per bin below)")
    for x, n in zip(centres, counts):
        bottom.annotate(str(n), (x, -4), ha="center", fontsize=7)
    bottom.legend(fontsize=7)
    return _save(fig, path)


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.tight_layout()
    fig.savefig(tmp, dpi=110)
    _pyplot().close(fig)
    tmp.replace(path)
    return path
