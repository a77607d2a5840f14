"""How the learned IK degrades under sensor noise: the PUMA 560 learned by decomposition from
noisy measurements, judged against the true arm.

Gaussian noise on every measured frame (F and F_I): sigma mm per axis on the position and the
matching angle on the rotation (sigma / 0.5 m radians, the rotation that moves a point 0.5 m
away, a link's length, by as much). 125, 216 and 512 movements; the paper's interpolating
PSOMs (whole grid and 4-node LPSOM, uniform and Chebyshev nodes) beside least squares on the
degree-1 trigonometric basis and the default fit (which chooses its basis from the data);
1000 test targets of the evaluation protocol.

    python scripts/noise_study.py [--quick]

Writes ``results/noise.md``.
"""

from __future__ import annotations

import argparse
import itertools
import math
from pathlib import Path
from typing import Any

from tqdm import tqdm

from torch_psom import robots
from torch_psom.experiments import TEST_COUNT, draw_targets, evaluate, learn, write_report

SIGMAS_MM = (0.0, 0.01, 0.1, 1.0)
LEVER_M = 0.5  # the matching angle: sigma / LEVER_M radians
# (name, node layout of the plan, keyword options of fit)
FITS: list[tuple[str, str, dict[str, Any]]] = [
    ("lagrange, whole grid", "uniform", {"basis": "lagrange"}),
    ("lagrange, whole grid", "chebyshev", {"basis": "lagrange"}),
    ("lagrange, local=4", "uniform", {"local": 4}),
    ("lagrange, local=4", "chebyshev", {"local": 4}),
    ("fourier degree 1", "chebyshev", {"basis": "fourier", "degree": 1}),
    ("default fit", "chebyshev", {}),
]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="125 movements, 200 targets")
    parser.add_argument("--out", type=Path, default=Path("results"))
    args = parser.parse_args(argv)
    qs, count = ((5,), 200) if args.quick else ((5, 6, 8), TEST_COUNT)
    puma = robots.load("puma560")
    targets = draw_targets(puma, count)
    jobs = list(itertools.product(qs, FITS, SIGMAS_MM))
    lines = [
        "| movements | fit | nodes | noise (mm / deg) | pos mean | pos p95 | pos max "
        "| ori mean | converged | pos mean / noise | basis chosen |",
        "|---:|:---|:---|---:|---:|---:|---:|---:|---:|---:|:---|",
    ]
    for q, (name, layout, options), sigma in tqdm(jobs, desc="noise study", unit="row"):
        degrees = math.degrees(sigma / 1000 / LEVER_M)
        model = learn(
            "composite", puma, q, layout=layout, position_sigma_mm=sigma,
            rotation_sigma_deg=degrees, noise_seed=q, **options,
        )  # fmt: skip
        e = evaluate(model, puma, targets)
        ratio = f"{e.position.mean / sigma:.2f}" if sigma > 0 else ""
        chosen = " / ".join(sorted({r.label for r in model.reports}))
        lines.append(
            f"| {q**3} | {name} | {layout} | {sigma:g} / {degrees:.3g} | {e.position.mean:.3g} "
            f"| {e.position.p95:.3g} | {e.position.max:.3g} | {e.orientation.mean:.3g} "
            f"| {100 * e.converged:.1f} % | {ratio} | {chosen} |"
        )
    text = write_report(
        args.out / "noise.md", "noise_study", argv, "Sensor noise",
        f"PUMA 560 learned by CompositeIK (k = 3) from noisy F and F_I, {count} test targets "
        "(seed 0), errors against the true arm in mm and degrees.", "\n".join(lines),
    )  # fmt: skip
    print(text)
    print(f"wrote {args.out / 'noise.md'}")


if __name__ == "__main__":
    main()
