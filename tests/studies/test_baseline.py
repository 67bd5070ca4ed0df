"""The LQR rows of `cartpole reproduce`: beside the paper's four, quoted by docs/explanation/lqr-estimation.md."""
from pathlib import Path

from cartpole.studies import reproduce
from cartpole.studies.reproduce import row_of, run_baseline, study_rows

PAGE = (Path(__file__).resolve().parents[2] / "docs" / "explanation" / "lqr-estimation.md").read_text()


def test_the_baseline_rows_are_the_docs(fmus, tmp_path):
    results = run_baseline(tmp_path, 10.0, *fmus, progress=False)
    rows = study_rows(results)
    assert sorted(results) == [("nominal", "lqr"), ("robust", "lqr")]
    assert "lqr" not in reproduce.METHODS              # never one of the paper's four
    for sc in reproduce.SCENARIOS:
        r = row_of(rows, sc, "lqr")
        assert (f"| {sc} | {r['iae_x1']:.4g} | {r['iae_x3']:.4g} | {r['itae_x1']:.4g} | "
                f"{r['itae_x3']:.4g} | {r['u_total_variation']:.4g} | {r['x3_peak']:.3g} |"
                ) in PAGE
        assert (tmp_path / "runs" / f"{sc}_lqr.csv").exists()
