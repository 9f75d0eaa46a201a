"""`fusekin fuse --trial all` writes each trial and drops it (its fused arrays and recordings) before
the next: the later trials' outputs must be exactly what fusing that trial alone gives."""
from pathlib import Path

from fusekin.cli import main

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "session_S01"


def test_trial_all_writes_each_trial_as_alone(tmp_path):
    assert main(["fuse", str(EXAMPLE), "--trial", "all", "--fusion", "ukf", "--out", str(tmp_path / "all"),
                 "--quiet"]) == 0
    written = sorted(p.name for p in (tmp_path / "all").iterdir())
    assert written == ["knee_flexion_r_1_fused.csv", "shoulder_abduction_r_1_fused.csv"]
    last = "shoulder_abduction_r_1"                            # fused after the first was dropped
    assert main(["fuse", str(EXAMPLE), "--trial", last, "--fusion", "ukf", "--out", str(tmp_path / "one.csv"),
                 "--quiet"]) == 0
    assert (tmp_path / "all" / f"{last}_fused.csv").read_bytes() == (tmp_path / "one.csv").read_bytes()
