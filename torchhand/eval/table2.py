"""Table 2 of the paper on MSRA-format subjects: every method with and without finger initialization."""
from __future__ import annotations

from .sweep import run_all

# Paper Table 2, subject 1 (real depth), mean error mm.
PAPER_SUBJECT1 = {"forth": 35.4, "forth*": 19.8, "pso": 29.3, "pso*": 20.3, "icp": 29.9, "icp*": 19.3,
                  "icp-pso": 10.1, "icp-pso*": 8.6}
ROWS = ("pso", "icp", "icp-pso")


def run_table2(data_dir, subject: str = "Subject1", scale: float | None = None, frames: str | None = None,
               methods=ROWS, config=None, progress: bool = True, workers: int = 1, address: str | None = None) -> dict:
    """{row: result} with rows like "icp-pso" and "icp-pso*" (finger init), each a run_tracking result;
    ``workers``/``address``: the rows as Ray tasks (:func:`torchhand.eval.sweep.run_all`)."""
    rows = [(m, fi) for m in methods for fi in (False, True)]
    runs = run_all([dict(data_dir=data_dir, subject=subject, scale=scale, method=m, finger_init=fi, frames=frames,
                         config=config) for m, fi in rows], workers, address, progress)
    return {m + ("*" if fi else ""): r for (m, fi), r in zip(rows, runs)}


def markdown_table(runs: dict, paper: dict = PAPER_SUBJECT1) -> str:
    head = "| row | mean error (mm) | ± 95% CI | success (< 10 mm) | FPS | paper, subject 1 |\n|---|---|---|---|---|---|\n"
    lines = [f"| {k} | {r['mean_error_mm']:.2f} | {r['ci95_mm']:.2f} | {100 * r['success_rate']:.1f}% | {r['fps']:.1f} |"
             f" {paper.get(k, float('nan')):.1f} |" for k, r in runs.items()]
    return head + "\n".join(lines) + "\n"
