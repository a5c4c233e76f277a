"""The checks of tests/slurm/run_slurm_test.sh must catch what they claim to catch.

Fast (no cluster): synthetic HDF5/CSV files, squeue dumps and Snakemake logs.
"""

import h5py
import numpy as np
import pandas as pd
import pytest
import slurm_check as sc

LOG = """Building DAG of jobs...
Job stats:
job            count
-----------  -------
homeostasis        1
reconstruct        3
fig_upsilon        1
all                1
total              6

Select jobs to execute...
[Mon Dec 14 04:30:29 2026]
localrule all:
    input: results/tables/upsilon.csv
"""

GOOD = """12|debug|rule_homeostasis_wildcards_regular_1|COMPLETED
13_1|debug|rule_reconstruct_wildcards_regular_0.25_0.2_0.5_1|COMPLETED
13_2|debug|rule_reconstruct_wildcards_regular_0.25_0.2_0.5_1|COMPLETED
13_3|debug|rule_reconstruct_wildcards_regular_0.25_0.2_0.5_1|COMPLETED
14|debug|rule_fig_upsilon_wildcards_fig5_upsilon_regular|COMPLETED
1|debug|(null)|COMPLETED
"""


def write_h5(path, x, attrs=None, provenance="run A"):
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "ecmfate-tissue/1"
        f.attrs["provenance"] = provenance
        g = f.create_group("snapshots/00000")
        g.attrs["t"] = 4.0
        g.create_dataset("cells/X", data=x)
        for k, v in (attrs or {}).items():
            f.attrs[k] = v


def test_h5_identical_apart_from_provenance(tmp_path):
    x = np.array([[0.1, 0.2], [0.3, np.nan]])
    write_h5(tmp_path / "a.h5", x, provenance="host a, 10:00")
    write_h5(tmp_path / "b.h5", x.copy(), provenance="host b, 11:00")
    assert sc.compare_h5(tmp_path / "a.h5", tmp_path / "b.h5") == []


@pytest.mark.parametrize("change", ["last_bit", "dtype", "shape", "attr", "missing"])
def test_h5_differences_are_found(tmp_path, change):
    x = np.array([[0.1, 0.2], [0.3, 0.4]])
    write_h5(tmp_path / "a.h5", x, attrs={"params": '{"dt": 0.01}'})
    y, attrs = x.copy(), {"params": '{"dt": 0.01}'}
    if change == "last_bit":
        y[1, 1] = np.nextafter(y[1, 1], 1.0)
    elif change == "dtype":
        y = y.astype(np.float32)
    elif change == "shape":
        y = y[:1]
    elif change == "attr":
        attrs = {"params": '{"dt": 0.02}'}
    write_h5(tmp_path / "b.h5", y, attrs=attrs)
    if change == "missing":
        with h5py.File(tmp_path / "b.h5", "a") as f:
            del f["snapshots/00000/cells/X"]
    problems = sc.compare_h5(tmp_path / "a.h5", tmp_path / "b.h5")
    assert len(problems) == 1, problems


def test_csv_exact(tmp_path):
    df = pd.DataFrame({"t": [4.0, 6.0], "upsilon": [1.1905110576217919, 0.0], "region": ["wound", "domain"]})
    df.to_csv(tmp_path / "a.csv", index=False)
    df.to_csv(tmp_path / "b.csv", index=False)
    assert sc.compare_csv(tmp_path / "a.csv", tmp_path / "b.csv") == []
    df.loc[0, "upsilon"] = np.nextafter(df.loc[0, "upsilon"], 2.0)
    df.to_csv(tmp_path / "c.csv", index=False)
    assert len(sc.compare_csv(tmp_path / "a.csv", tmp_path / "c.csv")) == 1


def test_compare_runs_file_sets(tmp_path, monkeypatch):
    monkeypatch.setattr(sc, "expected_outputs", lambda work: ["results/tables/upsilon.csv"])
    for name in ("ref", "other"):
        (tmp_path / name / "results/tables").mkdir(parents=True)
        pd.DataFrame({"a": [1]}).to_csv(tmp_path / name / "results/tables/upsilon.csv", index=False)
    problems, counts = sc.compare_runs(tmp_path / "ref", tmp_path / "other")
    assert problems == [] and counts == {".csv": 1}
    (tmp_path / "ref/results/figures").mkdir()
    (tmp_path / "ref/results/figures/fig.png").write_bytes(b"\x89PNG")
    problems, _ = sc.compare_runs(tmp_path / "ref", tmp_path / "other")
    assert len(problems) == 1 and "fig.png" in problems[0]


def test_planned_jobs_and_squeue_parsing():
    assert sc.planned_jobs(LOG) == {"homeostasis": 1, "reconstruct": 3, "fig_upsilon": 1, "all": 1}
    jobs = sc.parse_squeue(GOOD)
    assert [j["rule"] for j in jobs] == ["homeostasis"] + ["reconstruct"] * 3 + ["fig_upsilon"]
    assert [j["array"] for j in jobs] == [False, True, True, True, False]


def test_check_jobs_passes_on_a_good_run():
    problems, arrays = sc.check_jobs(GOOD, LOG, "debug", ["reconstruct"])
    assert problems == [] and arrays == {"reconstruct": 3}


def test_check_jobs_skips_local_rules():
    log = LOG + "localrule fig_upsilon:\n    input: x\n"
    dump = "\n".join(line for line in GOOD.splitlines() if "fig_upsilon" not in line)
    assert sc.check_jobs(dump, log, "debug", ["reconstruct"])[0] == []
    assert sc.check_jobs(GOOD, log, "debug", ["reconstruct"])[0] != []  # ran remotely after all


@pytest.mark.parametrize("dump, expect", [
    (GOOD.replace("14|debug", "14|other"), "outside partition"),
    (GOOD.replace("rule_fig_upsilon_wildcards_fig5_upsilon_regular|COMPLETED",
                  "rule_fig_upsilon_wildcards_fig5_upsilon_regular|FAILED"), "did not complete"),
    (GOOD.replace("13_1|", "15|").replace("13_2|", "16|").replace("13_3|", "17|"), "array task"),
    ("\n".join(GOOD.splitlines()[:-2]), "!= planned"),
])
def test_check_jobs_finds_problems(dump, expect):
    problems, _ = sc.check_jobs(dump, LOG, "debug", ["reconstruct"])
    assert any(expect in p for p in problems), problems
