"""Benchmark of the pose solvers on the shared real KITTI sample.

Oracle frustum labels of ``same_frame`` pairs (yaw in [-pi, pi], +-10 m along x
and z, 160 x 512 crop, 20480 points), in one run on the same inputs:

1. the batched inverse-projection solver against the same cost minimised init
   by init with ``scipy.optimize.least_squares`` and with Ceres (``pyceres``, if
   installed: the reference's solver library, Cauchy loss, DENSE_QR, up to 500
   iterations), from the same starts: time per frame, final cost and success;
2. success, median RTE / RRE and time per frame of every solver (2d, 4dof, 3d,
   2d with the KITTI / Oxford configs' robust options, RANSAC EPnP on grid
   labels), and of 2d (paper cost and robust options) with 2%, 5%, 10% of
   labels flipped;
3. accuracy and time against the number of inits (Table 2) and of points.

    python benchmarks/bench_solvers.py [--device cuda] [--perturbations 2]

Prints markdown tables for benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import math
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import least_squares

from deepi2p.datasets import KittiOdometry, Preprocessing
from deepi2p.geometry import pose_from_centre, registration_errors, registration_success, rotation_about_y
from deepi2p.solvers import PAPER_COST, GridPnPSolver, InverseProjectionSolver, SolverSchedule, flip_random
from deepi2p.solvers.core import FrustumProblem

ROOT = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_real_sample"
SIZE = (160, 512)


def kitti_problems(root: Path, perturbations: int, num_points: int = 20480) -> list[dict]:
    """``same_frame`` test samples of every frame of ``root``, ``perturbations``
    random ``G_r`` each (one dataset seed per perturbation)."""
    problems = []
    for seed in range(perturbations):
        dataset = KittiOdometry(
            root,
            ["00"],
            split="test",
            pairing="same_frame",
            cameras=[2],
            preprocessing=Preprocessing(num_points=num_points, num_nodes1=0, num_nodes2=0),
            seed=seed,
        )
        problems += [dataset[i] for i in range(len(dataset))]
    return problems


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def run_solver(solver, problems: list[dict], device: torch.device, labels_key: str = "frustum_label", noise=None):
    """Solve each problem alone (batch of 1); returns per-problem errors, success
    and seconds, and the final costs."""
    rte, rre, ok, seconds, costs = [], [], [], [], []
    for p in problems:
        labels = p[labels_key][None] if noise is None else noise(p)[None]
        args = (p["points"][None].to(device), labels.to(device), p["K"][None].to(device), SIZE)
        sync(device)
        start = time.perf_counter()
        result = solver(*args)
        sync(device)
        seconds.append(time.perf_counter() - start)
        errors = registration_errors(result.pose.cpu(), p["G_gt"][None])
        rte.append(errors["rte"].item())
        rre.append(errors["rre"].item())
        ok.append(bool(registration_success(errors["rte"], errors["rre"], solved=result.success.cpu()).item()))
        costs.append(result.cost.item())
    return {"rte": rte, "rre": rre, "ok": ok, "seconds": seconds, "cost": costs}


def summary(name: str, r: dict) -> str:
    return (
        f"| {name} | {len(r['ok'])} | {100 * np.mean(r['ok']):.1f}% | {np.median(r['rte']):.3f} | "
        f"{np.median(r['rre']):.2f} | {statistics.median(r['seconds']):.3f} |"
    )


def yaw_centre_problem(solver: InverseProjectionSolver, p: dict, starts: torch.Tensor):
    """The solver's cost on ``p`` (all points, oracle labels) as a function of
    ``theta = (yaw, centre x, centre z)``: ``(residual_and_jacobian, bound,
    theta0s, pose)``, with ``theta0s`` the starts ``(I, 4, 4)`` as thetas
    (centres clipped into the bound) and ``pose(theta) (4, 4)``."""
    points = p["points"][None].double()
    cost = solver.frustum_cost
    problem = FrustumProblem(
        points, p["frustum_label"][None].bool(), p["K"][None].double(), SIZE, cost.alpha, cost.z_min, cost.loss_scale
    )

    def pose(theta: np.ndarray) -> torch.Tensor:
        yaw = torch.tensor([theta[0]], dtype=torch.float64)
        return pose_from_centre(yaw, torch.from_numpy(np.asarray(theta)[None, 1:].copy()))[0]

    def residual_and_jacobian(theta: np.ndarray):
        # theta = (yaw, centre x, centre z): X = R(yaw) (P - c), so dr/dyaw is
        # the left yaw derivative z c_x - x c_z and dr/dc = -R^T c.
        G = pose(theta)[None, None]
        X = points[:, None] @ G[..., :3, :3].transpose(-1, -2) + G[..., None, :3, 3]
        r, c = problem.residual(X, grad=True)
        r, c, X = r[0, 0], c[0, 0], X[0, 0]
        R = rotation_about_y(torch.tensor(theta[0], dtype=torch.float64))
        dc = -(c @ R)[:, [0, 2]]
        J = torch.cat([(X[:, 2] * c[:, 0] - X[:, 0] * c[:, 2])[:, None], dc], 1)
        return r.numpy(), J.numpy()

    r, margin = solver.translation_range, solver.schedule.translation_margin
    bound = np.array([math.inf, r[0] + margin, r[2] + margin])
    theta0s = []
    for G in starts.double():
        centre = -(G[:3, :3].T @ G[:3, 3])
        theta0 = np.array([math.atan2(G[0, 2].item(), G[2, 2].item()), centre[0].item(), centre[2].item()])
        theta0[1:] = np.clip(theta0[1:], -bound[1:] + 1e-6, bound[1:] - 1e-6)
        theta0s.append(theta0)
    return residual_and_jacobian, bound, theta0s, pose


def scipy_solve(solver: InverseProjectionSolver, p: dict, starts: torch.Tensor) -> tuple[float, float, torch.Tensor]:
    """Minimise the solver's cost (all points, Cauchy) from each start ``(I, 4, 4)``
    with ``scipy.optimize.least_squares`` (trf, analytic Jacobian), one after
    another; returns (best final cost, seconds, best pose)."""
    residual_and_jacobian, bound, theta0s, pose = yaw_centre_problem(solver, p, starts)
    cache: dict = {}

    def evaluate(theta: np.ndarray):
        # least_squares asks for f and J at the same point: compute both once.
        key = theta.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = residual_and_jacobian(theta)
        return cache[key]

    start = time.perf_counter()
    best, best_theta = math.inf, theta0s[0]
    for theta0 in theta0s:
        fit = least_squares(
            lambda x: evaluate(x)[0],
            theta0,
            jac=lambda x: evaluate(x)[1],
            bounds=(-bound, bound),
            loss="cauchy",
            f_scale=solver.frustum_cost.loss_scale,
        )
        if fit.cost < best:
            best, best_theta = float(fit.cost), fit.x
    return best, time.perf_counter() - start, pose(best_theta)


def ceres_solve(solver: InverseProjectionSolver, p: dict, starts: torch.Tensor) -> tuple[float, float, torch.Tensor]:
    """The reference implementation's solver on the same cost: Ceres (pyceres)
    from each start, Cauchy loss, DENSE_QR, up to 500 iterations, one start
    after another; returns (best final cost, seconds, best pose)."""
    import pyceres

    residual_and_jacobian, bound, theta0s, pose = yaw_centre_problem(solver, p, starts)
    n = len(p["points"])

    class Cost(pyceres.CostFunction):
        def __init__(self):
            super().__init__()
            self.set_num_residuals(n)
            self.set_parameter_block_sizes([3])

        def Evaluate(self, parameters, residuals, jacobians):
            r, J = residual_and_jacobian(np.array(parameters[0], dtype=np.float64))
            residuals[:] = r
            if jacobians is not None and jacobians[0] is not None:
                jacobians[0][:] = J.reshape(-1)  # row-major (n, 3)
            return True

    options = pyceres.SolverOptions()
    options.linear_solver_type = pyceres.LinearSolverType.DENSE_QR
    options.max_num_iterations = 500
    options.minimizer_progress_to_stdout = False
    options.num_threads = torch.get_num_threads()
    start = time.perf_counter()
    best, best_theta = math.inf, theta0s[0]
    for theta0 in theta0s:
        theta = theta0.copy()
        problem = pyceres.Problem()
        problem.add_residual_block(Cost(), pyceres.CauchyLoss(solver.frustum_cost.loss_scale), [theta])
        for i in (1, 2):
            problem.set_parameter_lower_bound(theta, i, -bound[i])
            problem.set_parameter_upper_bound(theta, i, bound[i])
        summary = pyceres.SolverSummary()
        pyceres.solve(options, problem, summary)
        if summary.final_cost < best:
            best, best_theta = float(summary.final_cost), theta.copy()
    return best, time.perf_counter() - start, pose(best_theta)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=ROOT)
    parser.add_argument("--device", default="cpu")
    # Under a shared, loaded CPU 2 threads ran 3x slower than 1 (OpenMP spin-waits).
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--perturbations", type=int, default=2, help="random G_r per frame")
    parser.add_argument(
        "--scipy_frames", type=int, default=1, help="frames of the scipy comparison (~3 min each; 0 skips it)"
    )
    parser.add_argument(
        "--sweep_frames", type=int, default=8, help="problems of the init / point sweeps (0 skips them)"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    problems = kitti_problems(args.root, args.perturbations)
    print(
        f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, "
        f"device {device}, torch {torch.__version__}; {len(problems)} problems"
    )

    # Warm-up (allocator, kernels) so the first timing is not an outlier.
    run_solver(InverseProjectionSolver(**PAPER_COST), problems[:1], device)

    if args.scipy_frames:
        try:
            import pyceres  # noqa: F401

            engines = {"scipy": scipy_solve, "Ceres": ceres_solve}
        except ImportError:
            print("(pyceres not installed: the Ceres column is left out; pip install pyceres)")
            engines = {"scipy": scipy_solve}
        print("\n### Batched LM vs the same cost init by init, same starts (2d, 60 inits, 20480 points)\n")
        names = list(engines)
        print(
            "| frame | batched s | "
            + " | ".join(f"{e} s | speed-up vs {e}" for e in names)
            + " | batched cost | "
            + " | ".join(f"{e} best cost" for e in names)
            + " | success batched / "
            + " / ".join(names)
            + " |"
        )
        print("|---" * (3 + 3 * len(names)) + "|")
        solver = InverseProjectionSolver(**PAPER_COST)
        ratios: dict[str, list[float]] = {e: [] for e in names}
        successes = {e: [] for e in ("batched", *names)}
        for i, p in enumerate(problems[: args.scipy_frames]):
            # The batched time is the median of 3 runs: the CPU is shared and noisy.
            batched = run_solver(solver, [p] * 3, device)
            starts = solver.starts(
                p["points"][None],
                p["frustum_label"][None].bool(),
                p["K"][None],
                SIZE,
                torch.Generator().manual_seed(solver.seed),
            )[1][0]
            batched_s = statistics.median(batched["seconds"])
            successes["batched"].append(batched["ok"][0])
            cells, costs, oks = [], [], []
            for name, solve in engines.items():
                cost, seconds, pose = solve(solver, p, starts)
                errors = registration_errors(pose[None].float(), p["G_gt"][None])
                ok = bool(registration_success(errors["rte"], errors["rre"]).item())
                successes[name].append(ok)
                ratios[name].append(seconds / batched_s)
                cells.append(f"{seconds:.2f} | {ratios[name][-1]:.0f}x")
                costs.append(f"{cost:.3f}")
                oks.append("yes" if ok else "no")
            print(
                f"| {i} | {batched_s:.3f} | "
                + " | ".join(cells)
                + f" | {batched['cost'][0]:.3f} | "
                + " | ".join(costs)
                + f" | {'yes' if batched['ok'][0] else 'no'} / "
                + " / ".join(oks)
                + " |"
            )
        for name in names:
            print(f"\nmedian speed-up vs {name}: {statistics.median(ratios[name]):.0f}x")
        print("success over these frames: " + ", ".join(f"{k} {100 * np.mean(v):.0f}%" for k, v in successes.items()))

    print("\n### Solvers, oracle labels\n")
    print("| solver | pairs | success | median RTE (m) | median RRE (deg) | s / frame |")
    print("|---|---|---|---|---|---|")
    for dof in ("2d", "4dof", "3d"):
        print(
            summary(
                f"InverseProjection dof={dof}",
                run_solver(InverseProjectionSolver(dof=dof, **PAPER_COST), problems, device),
            )
        )
    # the solver's defaults, the KITTI and Oxford configs' solver
    print(
        summary(
            "InverseProjection dof=2d, robust options (configs/kitti.yaml)",
            run_solver(InverseProjectionSolver(), problems, device),
        )
    )
    pnp = run_solver(GridPnPSolver(), problems, torch.device("cpu"), labels_key="grid_label")
    print(summary("GridPnP (RANSAC EPnP, grid labels)", pnp))
    for rate in (0.02, 0.05, 0.10):
        generator = torch.Generator().manual_seed(0)

        def noise(p, rate=rate, generator=generator):
            return flip_random(p["frustum_label"][None], rate, generator)[0]

        name = f"InverseProjection dof=2d, {100 * rate:.0f}% random flips"
        print(summary(name, run_solver(InverseProjectionSolver(**PAPER_COST), problems, device, noise=noise)))
        generator.manual_seed(0)  # the same flips for the robust options
        name = f"InverseProjection dof=2d, robust options, {100 * rate:.0f}% random flips"
        print(summary(name, run_solver(InverseProjectionSolver(), problems, device, noise=noise)))

    sweep = problems[: args.sweep_frames]
    if not sweep:
        return
    print(f"\n### Number of inits (Table 2), dof=2d, {len(sweep)} pairs\n")
    print("| inits | grid | pairs | success | median RTE (m) | median RRE (deg) | s / frame |")
    print("|---|---|---|---|---|---|---|")
    for grid in (21, 0):
        for inits in (1, 10, 30, 60):
            r = run_solver(
                InverseProjectionSolver(num_inits=inits, schedule=SolverSchedule(grid_size=grid), **PAPER_COST),
                sweep,
                device,
            )
            print(summary(f"{inits} | {'21x21' if grid else 'none (paper)'}", r))

    print(f"\n### Number of points, dof=2d, 60 inits, {len(sweep)} pairs\n")
    print("| points | pairs | success | median RTE (m) | median RRE (deg) | s / frame |")
    print("|---|---|---|---|---|---|")
    for n in (5120, 10240, 20480):
        subset = [dict(p, points=p["points"][:n], frustum_label=p["frustum_label"][:n]) for p in sweep]
        print(summary(str(n), run_solver(InverseProjectionSolver(**PAPER_COST), subset, device)))


if __name__ == "__main__":
    main()
