"""drivers/chapter4.py on a synthetic summary table with a known answer: runs on the St line whose
T_bub follow the thesis's (4.3) exactly give back A_T, B_T, and the comparison table prints the
thesis's law at each run's St with its propagated error."""
import csv
import importlib.util
import math
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _driver():
    spec = importlib.util.spec_from_file_location("chapter4", ROOT / "drivers" / "chapter4.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_synthetic_st_line_gives_back_the_thesis_fit(tmp_path):
    ch4 = _driver()
    rows = []
    for St in (1.0, 3.0, 10.0, 30.0, 100.0):
        T = 5.33 * St + 30.9                       # exactly (4.3)
        H = 3.087 * math.log(St) + 16.51           # exactly (4.8), natural log
        if St < 5.0:
            # below St_c the thesis does not fit (4.8): a drifting H there (bubbling by var(H))
            # must not enter the fit (fits.H_FIT_MIN_ST)
            H += 5.0
        rows.append({"physics.stokes": St, "physics.u_inf": 0.3, "flow_state": "bubbling",
                     "T_bub": T, "T_bub_err": 0.02 * T, "T_bub_n": 5,
                     "H_bar": H, "H_bar_err": 0.1, "H_bar_n": 5,
                     "E_bar": 0.1, "E_bar_err": 0.01, "E_bar_n": 5})
    path = tmp_path / "summary.csv"
    keys = list(rows[0])
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, keys)
        w.writeheader()
        w.writerows(rows)
    out = tmp_path / "out"
    assert ch4.main(["--table", str(path), "--out", str(out)]) == 0
    text = (out / "comparison.md").read_text()
    # the thesis's law at St = 10: 5.33 * 10 + 30.9 = 84.2, error hypot(0.15 * 10, 4.4) = 4.6
    assert "| 84.2 +- 4.6 |" in text
    # the fits of exact data recover the thesis's parameters (difference 0.0 combined errors)
    for name, value in (("A_T", 5.33), ("B_T", 30.9), ("C_H", 3.087), ("D_H", 16.51)):
        line = next(ln for ln in text.splitlines() if f"| {name} |" in ln)
        ours = float(line.split("|")[3].split("+-")[0])
        assert ours == pytest.approx(value, rel=1e-6), line
        assert line.rstrip().endswith("+0.0 |") or line.rstrip().endswith("-0.0 |"), line


def test_compare_two_sets_with_a_json_summary(tmp_path):
    """--with-json adds a summary made before (fluidbed analyze --json); --compare writes this
    set's runs beside another table's at the same (St, u_inf), "-" where it has none."""
    import json
    ch4 = _driver()
    summ = {"physics.stokes": 10.0, "physics.u_inf": 0.3, "flow_state": "bubbling",
            "E_bar": {"value": 0.08, "stderr": 0.026, "n": 5},
            "H_bar": {"value": 19.2, "stderr": 0.7, "n": 5},
            "voids": {"fraction_with_bubbles": 0.56, "mean_count": 0.6, "radius_mean": 5.8,
                      "rise_velocity": None},
            "columns": {"frames": 45, "z_range": [3.0, 21.5], "phi_mean": 0.40,
                        "min_over_mean": 0.8153, "std_over_mean": 0.0983,
                        "frame_std_over_mean": 0.112},
            "not_estimated": {"T_bub": "2 upward crossings"}, "T_bub": None}
    js = tmp_path / "point.json"
    js.write_text(json.dumps(summ))
    other = tmp_path / "other.csv"
    with open(other, "w", newline="") as fh:
        w = csv.DictWriter(fh, ["physics.stokes", "physics.u_inf", "flow_state", "E_bar",
                                "E_bar_err", "T_bub", "T_bub_err"])
        w.writeheader()
        w.writerow({"physics.stokes": 10, "physics.u_inf": 0.3, "flow_state": "bubbling",
                    "E_bar": 0.1227, "E_bar_err": 0.004, "T_bub": 99.0, "T_bub_err": 18.0})
        w.writerow({"physics.stokes": 10, "physics.u_inf": 0.5, "flow_state": "bubbling",
                    "E_bar": 0.27, "E_bar_err": 0.01})
    out = tmp_path / "out"
    assert ch4.main(["--with-json", str(js), "--compare", str(other), "--label", "3D",
                     "--compare-label", "quasi-2D", "--out", str(out)]) == 0
    lines = (out / "compare.md").read_text().splitlines()
    assert lines[0].startswith("| St | u_inf | 3D: state | 3D: E_bar (U0^2) |")
    assert "quasi-2D: T_bub (a/U0)" in lines[0]
    assert len(lines) == 3                     # the one run of this set; 0.5 only in the other
    row = [c.strip() for c in lines[2].split("|")[1:-1]]
    assert row[:4] == ["10", "0.3", "bubbling", "0.08 +- 0.026"]
    assert row[8] == "56 %" and row[9] == "0.82 / 0.098"
    assert row[10] == "bubbling" and row[11] == "0.123 +- 0.004"
    assert row[15] == "99 +- 18"               # the other set's T_bub; ours "-" (not estimated)
    assert row[7] == "-" and row[17] == "-"    # no columns in the other table
    # a JSON that is not a run summary is refused by name
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    with pytest.raises(SystemExit, match="not a run summary"):
        ch4.main(["--with-json", str(bad), "--out", str(out)])


def test_replicas_driver_fits_every_replica(tmp_path):
    # two tables (seed 1; seeds 2, 3) of a synthetic St line on T = 5 St + 40 with replicas
    # scattered by +-3 about it and error bars of 3: the table lists the three runs per St with
    # their sd / rms (~1), and both fits give back A_T = 5, B_T = 40 within their errors
    spec = importlib.util.spec_from_file_location("replicas", ROOT / "drivers" / "replicas.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    cols = ["physics.stokes", "physics.u_inf", "seed", "T_bub", "T_bub_err"]
    offsets = {1: 0.0, 2: 3.0, 3: -3.0}
    paths = []
    for name, seeds in (("a.csv", [1]), ("b.csv", [2, 3])):
        p = tmp_path / name
        with open(p, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for St in (1.0, 3.0, 10.0, 30.0, 100.0):
                for s in seeds:
                    w.writerow([St, 0.3, s, 5.0 * St + 40.0 + offsets[s], 3.0])
        paths.append(str(p))
    out = tmp_path / "r.md"
    assert mod.main(paths + ["--out", str(out)]) == 0
    text = out.read_text()
    row10 = [ln for ln in text.splitlines() if ln.startswith("| T_bub | 10 |")][0]
    assert "1: 90 +- 3, 2: 93 +- 3, 3: 87 +- 3" in row10 and "| 3 | 90 | 3 |" in row10
    assert row10.rstrip().endswith("| 1 |")                     # sd 3 against error bars 3
    fits = [ln for ln in text.splitlines() if ln.startswith("| seed 1") or ln.startswith("| every")]
    assert "5.00 +- " in fits[0] and "40.0 +- " in fits[0] and "| 5 |" in fits[0]
    assert "5.00 +- " in fits[1] and "40.0 +- " in fits[1] and "| 15 |" in fits[1]


def test_replicas_driver_on_the_u_line(tmp_path):
    # the u_inf line at St = 10 with three seeds of mu_e per point: one table row per u_inf,
    # the runs in seed order, and the St line's (4.3) section left out
    spec = importlib.util.spec_from_file_location("replicas", ROOT / "drivers" / "replicas.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    p = tmp_path / "u.csv"
    with open(p, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["physics.stokes", "physics.u_inf", "seed", "mu_e", "mu_e_err"])
        for u in (0.1, 0.2, 0.3):
            for s, off in ((3, -0.02), (1, 0.0), (2, 0.02)):
                w.writerow([10.0, u, s, 0.2 + off, 0.02])
        w.writerow([3.0, 0.3, 1, 9.0, 1.0])          # another line: not in the table
    out = tmp_path / "u.md"
    assert mod.main([str(p), "--line", "u", "--St", "10", "--out", str(out)]) == 0
    text = out.read_text()
    rows = [ln for ln in text.splitlines() if ln.startswith("| mu_e |")]
    assert len(rows) == 3 and text.startswith("## Replicas of the u_inf line at St = 10")
    assert "| mu_e | 0.2 | 1: 0.2 +- 0.02, 2: 0.22 +- 0.02, 3: 0.18 +- 0.02 | 3 | 0.2 | 0.02 |" in rows[1]
    assert rows[1].rstrip().endswith("| 1 |")                 # sd 0.02 against error bars 0.02
    assert "(4.3)" not in text
