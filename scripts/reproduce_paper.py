"""Reproduce the paper's Tables I and II and Fig. 4 on the PUMA 560.

Every row learns the arm from simulated measurements of its movement plan and solves the test
set of the evaluation protocol (``torch_psom.experiments``), in three settings: least squares on
the degree-1 trigonometric basis (``fourier``, what the default fit picks for a rigid arm;
from 3 nodes per joint), interpolation over the whole grid (``lagrange``) and the paper's own
(4-node LPSOM, one start, position in metres). Both workspaces, both methods: classic
(Table I, 64 ... 15625 movements) and composite (Table II, 8 ... 512).

    python scripts/reproduce_paper.py [--quick] [--layout chebyshev] [--local 4]

Writes ``results/table_1.md``, ``results/table_2.md``, ``results/enlarged.md``,
``results/fig4.png`` and a TensorBoard run under ``runs/reproduce_paper`` (scalars per row
against movements, the figure, and the settings as hparams).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from torch_psom import robots
from torch_psom.experiments import (
    SETTINGS,
    TABLE_I_Q,
    TABLE_II_Q,
    TEST_COUNT,
    Method,
    Row,
    draw_targets,
    feasible,
    markdown_table,
    table_row,
)
from torch_psom.figures import error_curves, log_figure, save_figure

WORKSPACES = ("paper", "enlarged")


def jobs(quick: bool) -> list[tuple[str, Method, int, str]]:
    """``(workspace, method, q, setting)`` of every row, the cheap ones first."""
    classic_q = TABLE_I_Q[:2] if quick else TABLE_I_Q
    composite_q = TABLE_II_Q[:3] if quick else TABLE_II_Q
    out: list[tuple[str, Method, int, str]] = []
    for workspace in WORKSPACES:
        for setting in SETTINGS:
            for method, qs in (("composite", composite_q), ("classic", classic_q)):
                out += [(workspace, method, q, setting) for q in qs if feasible(setting, q)]
    return out


def write_tables(rows: list[Row], out: Path, header: str) -> list[Path]:
    """The Markdown tables: Table I, Table II (paper workspace) and the enlarged workspace."""
    paths = []
    parts = [
        ("table_1.md", "Table I: classic (one PSOM over 6 joints), paper workspace", "classic"),
        ("table_2.md", "Table II: composite (virtual robots, k = 3), paper workspace", "composite"),
    ]
    for name, title, method in parts:
        chosen = [r for r in rows if r.workspace == "paper" and r.method == method]
        text = f"# {title}\n\n{header}\n\n{markdown_table(chosen)}"
        paths.append(out / name)
        paths[-1].write_text(text)
    text = f"# Enlarged workspace (Fig. 4)\n\n{header}\n"
    for method in ("composite", "classic"):
        chosen = [r for r in rows if r.workspace == "enlarged" and r.method == method]
        text += f"\n## {method}\n\n{markdown_table(chosen)}"
    paths.append(out / "enlarged.md")
    paths[-1].write_text(text)
    return paths


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer rows and 200 targets")
    parser.add_argument("--layout", choices=("uniform", "chebyshev"), default="uniform")
    parser.add_argument("--local", type=int, default=None, help="LPSOM size for every row")
    parser.add_argument("--out", type=Path, default=Path("results"))
    parser.add_argument("--runs", type=Path, default=Path("runs"))
    args = parser.parse_args(argv)
    count = 200 if args.quick else TEST_COUNT
    command = "python scripts/reproduce_paper.py " + " ".join(argv or sys.argv[1:])
    header = (
        f"`{command.strip()}`: PUMA 560, {count} test targets (seed 0), {args.layout} nodes"
        f"{'' if args.local is None else f', local={args.local}'}. Errors in mm and degrees; "
        "`fourier` is least squares on the degree-1 trigonometric basis (what the default fit "
        "picks for a rigid arm), `lagrange` interpolation over the whole grid, `paper` the "
        "paper's settings (local=4, one start, position in metres). The paper's values are "
        "its means."
    )
    args.out.mkdir(parents=True, exist_ok=True)
    arms = {w: robots.load("puma560", joint_ranges=w) for w in WORKSPACES}
    targets = {w: draw_targets(arm, count) for w, arm in arms.items()}
    rows: list[Row] = []
    run = args.runs / "reproduce_paper" / time.strftime("%Y%m%d-%H%M%S")
    with SummaryWriter(run) as writer:
        for workspace, method, q, setting in tqdm(jobs(args.quick), desc="rows", unit="row"):
            row = table_row(
                method, arms[workspace], q, workspace, setting, targets[workspace],
                layout=args.layout, local=args.local,
            )  # fmt: skip
            rows.append(row)
            prefix = f"{workspace}/{method}/{setting}"
            for name, value in (
                ("position_mean_mm", row.position.mean),
                ("position_max_mm", row.position.max),
                ("orientation_mean_deg", row.orientation.mean),
                ("converged_fraction", row.converged),
            ):
                writer.add_scalar(f"{prefix}/{name}", value, row.movements)
        paths = write_tables(rows, args.out, header)
        figure = error_curves(rows)
        paths.append(save_figure(figure, args.out / "fig4.png", close=False))
        log_figure(writer, "fig4", figure)
        best = {f"{r.workspace}/{r.method}/{r.setting}": r for r in rows}
        writer.add_hparams(
            {"layout": args.layout, "local": str(args.local), "targets": count},
            {f"hparam/{key}/position_mean_mm": r.position.mean for key, r in best.items()},
            run_name=".",
        )
    for path in paths:
        print(f"wrote {path}")
    print(f"TensorBoard: tensorboard --logdir {run}")
    print((args.out / "table_2.md").read_text())


if __name__ == "__main__":
    main()
