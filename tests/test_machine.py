"""dartil.machine: the record of where a result was computed."""

import json
import os

import pandas as pd

from dartil.experiments.cells import read_cell, write_cell
from dartil.machine import VECTOR_FLAGS, describe, has_bf16, summary


def test_the_description_is_this_machines_cpu_and_its_vector_flags():
    described = describe()
    assert described["cpus"] == os.cpu_count()
    assert set(described["vector"]) <= set(VECTOR_FLAGS)
    with open("/proc/cpuinfo", encoding="utf-8") as lines:  # (the test machines are Linux)
        text = lines.read()
    flags = next(line for line in text.splitlines() if line.startswith("flags")).split()
    assert described["vector"] == [flag for flag in VECTOR_FLAGS if flag in flags]
    assert described["cpu"] in text
    json.dumps(described)  # it goes into a JSON header


def test_a_summary_line_names_the_cpu_flags_and_torch_threads():
    assert summary({"cpu": "Xeon", "cpus": 2, "vector": ["avx2", "avx512f"]}) == (
        "Xeon, 2 CPUs, avx2 avx512f"
    )
    one = {"cpu": "EPYC", "cpus": 4, "vector": [], "torch": "2.13.0", "torch_threads": 1}
    assert summary(one) == "EPYC, 4 CPUs, no AVX2 or newer, torch 2.13.0 on 1 thread"
    assert summary({**one, "torch_threads": 2}).endswith("on 2 threads")


def test_bf16_hardware_is_told_by_the_flags():
    assert has_bf16({"vector": ["avx2", "avx512f", "amx_bf16", "amx_tile"]})
    assert has_bf16({"vector": ["avx512_bf16"]})
    assert not has_bf16({"vector": ["avx2", "avx512f"]})
    assert not has_bf16({"cpu": "older dartil's record"})


def test_a_cell_records_its_machine_and_an_older_cell_reads_without_one(tmp_path):
    frame = pd.DataFrame({"x": [1, 2], "reward": [0.5, 0.25]})
    path = tmp_path / "p0-m00-e000.csv"
    write_cell(path, frame, "digest")
    assert read_cell(path, "digest", 2).attrs["machine"] == describe()
    header, _, body = path.read_text().partition("\n")
    record = json.loads(header[len("# dartil-cell ") :])
    del record["machine"]  # as dartil wrote cells before the record
    path.write_text("# dartil-cell " + json.dumps(record) + "\n" + body)
    older = read_cell(path, "digest", 2)
    assert older.attrs["machine"] is None
    pd.testing.assert_frame_equal(older, frame)
