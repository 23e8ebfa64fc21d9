"""The papers' published values that `ngp bench paper` prints beside its own: the stored data
equals a second transcription of the papers' tables (typed again here from the papers' text, not
copied from the data file), every block names its source and units, and the statistics the
claims use (Spearman's rho with ties, reading a curve, the time to reach a value) agree with
closed forms."""

from __future__ import annotations

import json
import math

import pytest

from ngpkit.bench.paper import values
from ngpkit.bench.paper.stats import rising_prefix, spearman, swapped_pairs, time_to_reach, value_at
from ngpkit.errors import NgpError

# NeRF (Mildenhall et al. 2020), Table 2: (label, PSNR, SSIM, LPIPS), rows 1 to 9
NERF_TABLE2 = [
    ("No PE, VD, H", 26.67, 0.906, 0.136),
    ("No Pos. Encoding", 28.77, 0.924, 0.108),
    ("No View Dependence", 27.66, 0.925, 0.117),
    ("No Hierarchical", 30.06, 0.938, 0.109),
    ("Far Fewer Images", 27.78, 0.925, 0.107),
    ("Fewer Images", 29.79, 0.940, 0.096),
    ("Fewer Frequencies", 30.59, 0.944, 0.088),
    ("More Frequencies", 30.81, 0.946, 0.096),
    ("Complete Model", 31.01, 0.947, 0.081),
]

# NeRF, Table 6 (per scene), the lego column: (PSNR, SSIM, LPIPS), rows 1 to 9
NERF_TABLE6_LEGO = [(26.38, 0.882, 0.178), (27.75, 0.903, 0.128), (29.93, 0.947, 0.088), (31.42, 0.951, 0.072),
                    (27.97, 0.930, 0.081), (31.53, 0.957, 0.055), (30.77, 0.947, 0.071), (32.50, 0.961, 0.050),
                    (32.54, 0.961, 0.050)]
# and the PSNR of every scene for the complete model and for row 1 (No PE, VD, H)
NERF_TABLE6_COMPLETE = {"chair": 33.00, "drums": 25.01, "ficus": 30.13, "hotdog": 36.18, "lego": 32.54,
                        "materials": 29.62, "mic": 32.91, "ship": 28.65}
NERF_TABLE6_ROW1 = {"chair": 28.44, "drums": 23.11, "ficus": 25.17, "hotdog": 32.24, "lego": 26.38,
                    "materials": 24.69, "mic": 28.16, "ship": 25.12}

# Instant-NGP (Müller et al. 2022), Table 2, scene by scene then the average
NGP_SCENES = ["mic", "ficus", "chair", "hotdog", "materials", "drums", "ship", "lego", "avg"]
NGP_TABLE2 = {
    "Ours: Hash (1 s)": [26.09, 21.30, 21.55, 21.63, 22.07, 17.76, 20.38, 18.83, 21.202],
    "Ours: Hash (5 s)": [32.60, 30.35, 30.77, 33.42, 26.60, 23.84, 26.38, 30.13, 29.261],
    "Ours: Hash (15 s)": [34.76, 32.26, 32.95, 35.56, 28.25, 25.23, 28.56, 33.68, 31.407],
    "Ours: Hash (1 min)": [35.92, 33.05, 34.34, 36.78, 29.33, 25.82, 30.20, 35.63, 32.635],
    "Ours: Hash (5 min)": [36.22, 33.51, 35.00, 37.40, 29.78, 26.02, 31.10, 36.39, 33.176],
    "Ours: Frequency (1 min)": [26.62, 24.72, 28.51, 32.61, 26.36, 21.33, 24.32, 28.88, 26.669],
    "Ours: Frequency (5 min)": [31.89, 28.74, 31.02, 34.86, 28.93, 24.18, 28.06, 32.77, 30.056],
    "mip-NeRF (~hours)": [36.51, 33.29, 35.14, 37.48, 30.71, 25.48, 30.41, 35.70, 33.090],
    "NSVF (~hours)": [34.27, 31.23, 33.19, 37.14, 32.68, 25.18, 27.93, 32.29, 31.739],
    "NeRF (~hours)": [32.91, 30.13, 33.00, 36.18, 29.62, 25.01, 28.65, 32.54, 31.005],
}

# Instant-NGP, Figure 6 (as issue 27 quotes it): (log2 T, trainable parameters, PSNR)
NGP_FIGURE6 = [(12, 117_000, None), (17, 2_700_000, None), (22, 47_500_000, 29.8)]


def test_nerf_table2_equals_the_second_transcription():
    rows = values.nerf_rows()
    assert [r["row"] for r in rows] == list(range(1, 10))
    assert [(r["label"], r["psnr"], r["ssim"], r["lpips"]) for r in rows] == NERF_TABLE2
    assert [r["images"] for r in rows] == [100, 100, 100, 100, 25, 50, 100, 100, 100]
    assert [r["L"] for r in rows] == [None, None, 10, 10, 10, 10, 5, 15, 10]


def test_nerf_table6_equals_the_second_transcription():
    lego = values.nerf_scene_rows("lego")
    assert [r["name"] for r in lego] == [r["name"] for r in values.nerf_rows()]
    assert [(r["psnr"], r["ssim"], r["lpips"]) for r in lego] == NERF_TABLE6_LEGO
    assert {scene: values.nerf_scene_rows(scene)[-1]["psnr"] for scene in NERF_TABLE6_COMPLETE} == NERF_TABLE6_COMPLETE
    assert {scene: values.nerf_scene_rows(scene)[0]["psnr"] for scene in NERF_TABLE6_ROW1} == NERF_TABLE6_ROW1
    assert values.nerf_scene_rows("fern") == []
    # the complete model's row of Table 6 is Instant-NGP's "NeRF (~hours)" row, per scene
    ngp_nerf = {r["label"]: r for r in values.paper_values()["ngp_table2"]["rows"]}["NeRF (~hours)"]["psnr"]
    order = values.paper_values()["ngp_table2"]["scene_order"]
    assert {scene: ngp_nerf[order.index(scene)] for scene in NERF_TABLE6_COMPLETE} == NERF_TABLE6_COMPLETE


def test_ngp_table2_equals_the_second_transcription():
    table = values.paper_values()["ngp_table2"]
    assert table["scene_order"] == NGP_SCENES
    assert {r["label"]: r["psnr"] for r in table["rows"]} == NGP_TABLE2
    lego = {r["label"]: r["psnr"] for r in values.ngp_scene_rows("lego")}
    assert lego["Ours: Frequency (5 min)"] == 32.77 and lego["Ours: Hash (5 min)"] == 36.39
    assert values.paper_budgets() == [1, 5, 15, 60, 300]
    assert values.ngp_scene_rows("fern") == []
    assert (table["speedup_claim"]["low"], table["speedup_claim"]["high"]) == (20, 60)


def test_the_frequency_baseline_is_appendix_d():
    assert values.frequency_overrides() == {
        "model.encoding": "frequency", "model.freq_bands": 16, "model.hidden": 256, "model.density_layers": 7,
        "model.color_layers": 1, "optim.lr": 1e-3}


def test_figure6_and_figure4_as_quoted():
    assert [(r["log2_T"], r["params"], r["psnr"]) for r in values.figure6()["rows"]] == NGP_FIGURE6
    assert (values.figure6()["image"]["width"], values.figure6()["image"]["height"]) == (20000, 23466)
    assert values.figure6()["unverified"], "the figure's rows come from the issue, and say so"
    f4 = values.figure4()
    assert (f4["constant_speed_max_log2_T"], f4["l2_cache_bytes"], f4["bytes_per_entry"]) == (19, 6 * 2**20, 2)


def test_every_block_names_its_source_and_units():
    data = values.paper_values()
    for block in values.BLOCKS:
        entry = data[block]
        assert entry["paper"] and entry["where"] and entry["verified"], block
        assert "page" in entry["where"] or "Appendix" in entry["where"], block
        for metric, spec in entry["metrics"].items():
            assert spec["unit"], (block, metric)
    assert data["nerf_table2"]["metrics"]["psnr"]["unit"] == "dB"
    broken = json.loads(values.VALUES_FILE.read_text())
    del broken["ngp_table2"]["metrics"]["psnr"]["unit"]
    with pytest.raises(NgpError, match=r"ngp_table2\.metrics\.psnr\.unit"):
        values.check_values(broken)
    del broken["nerf_table2"]["where"]
    with pytest.raises(NgpError, match=r"nerf_table2\.where: missing"):
        values.check_values(broken)


def test_spearman_against_closed_forms():
    # no ties: rho = 1 - 6 sum(d^2) / (n (n^2 - 1)); d = (0, 1, 1, 0) gives 1 - 12 / 60
    assert spearman([1, 2, 3, 4], [10, 30, 20, 40]) == pytest.approx(0.8)
    assert spearman([1, 2, 3, 4, 5], [5, 4, 3, 2, 1]) == pytest.approx(-1.0)
    # a tie takes the average rank: (1, 2.5, 2.5, 4) against (1, 2, 3, 4) is 4.5 / sqrt(5 * 4.5)
    assert spearman([1, 2, 3, 4], [7, 8, 8, 9]) == pytest.approx(3 / math.sqrt(10))


def test_swapped_pairs_name_the_pairs_ordered_the_other_way():
    names = ["a", "b", "c"]
    assert swapped_pairs(names, [3, 2, 1], [3, 1, 2]) == [("b", "c")]
    assert swapped_pairs(names, [3, 2, 1], [1, 2, 3]) == [("a", "b"), ("a", "c"), ("b", "c")]
    assert swapped_pairs(names, [3, 2, 1], [2, 2, 1]) == []  # a tie orders nothing


def test_reading_curves():
    curve = [(1.0, 10.0), (10.0, 20.0), (100.0, 30.0)]
    assert value_at(curve, 10.0) == 20.0
    assert value_at(curve, math.sqrt(10.0)) == pytest.approx(15.0)  # halfway in log time
    assert value_at(curve, 105.0) == 30.0 and value_at(curve, 200.0) is None and value_at(curve, 0.5) is None
    assert time_to_reach(curve, 25.0) == (pytest.approx(10.0 * math.sqrt(10.0)), "at")
    assert time_to_reach(curve, 5.0) == (1.0, "by")
    assert time_to_reach(curve, 31.0) == (None, "never")
    assert rising_prefix([1.0, 2.0, 3.0, 2.5, 4.0]) == 3 and rising_prefix([2.0, 1.0]) == 1


def test_the_papers_own_speedup_on_lego():
    from ngpkit.bench.paper.time_table import paper_speedup

    sp = paper_speedup("lego")
    # Frequency (5 min) 32.77 dB lies between the hash rows at 5 s (30.13) and 15 s (33.68)
    w = (32.77 - 30.13) / (33.68 - 30.13)
    assert sp["hash_seconds"] == pytest.approx(5 * 3**w) and sp["how"] == "at"
    assert sp["speedup"] == pytest.approx(300 / (5 * 3**w))
    assert 20 <= sp["speedup"] <= 60
