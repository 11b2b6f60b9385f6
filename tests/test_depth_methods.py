"""The ground, learned and fused distance methods, their features and the KITTI box reader.

Fixtures: tests/data/depth/ (KITTI labels, CC BY-NC-SA 3.0, Geiger et al. CVPR 2012).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from monodist.camera import Intrinsics
from monodist.depth.dataset import drive_folds, is_holdout, load_kitti_boxes
from monodist.depth.features import (
    CLASSES,
    FEATURE_NAMES,
    N_FEATURES,
    border_cuts,
    box_features,
    class_index,
)
from monodist.depth.fused import (
    CueCalibration,
    FusedDistance,
    FusionCalibration,
    fuse_log,
)
from monodist.depth.ground import GroundDistance, ground
from monodist.depth.learned import LearnedDistance, default_model_path
from monodist.detections import Detections
from monodist.distance import get_method
from monodist.errors import MonodistError
from monodist.kitti import kitti_frame_size

DATA = Path(__file__).parent / "data" / "depth"
KITTI = Intrinsics(721.5377, 721.5377, 609.5593, 172.854)
FRAME = (1242, 375)
NAMES = ("car", "truck", "person")


def dets(xyxy: list[list[float]], class_id: list[int] | None = None) -> Detections:
    n = len(xyxy)
    return Detections(np.array(xyxy), np.ones(n), np.array(class_id or [0] * n), NAMES)


def labelled_cars(frame: str) -> tuple[Detections, Intrinsics, tuple[int, int], np.ndarray]:
    """The Car labels of a fixture frame as Detections, its P2 intrinsics, size, label depths."""
    boxes = load_kitti_boxes(DATA / "object")
    b = boxes[(boxes.frame == f"object/{frame}") & (boxes.cls == CLASSES.index("Car"))]
    k = Intrinsics(b.fx[0], b.fy[0], b.cx[0], b.cy[0])
    return dets(b.xyxy.tolist()), k, (int(b.frame_w[0]), int(b.frame_h[0])), b.depth_m


# --- ground --------------------------------------------------------------------------------


def test_ground_depth_formula_and_back_projection() -> None:
    # Bottom edge 72.146 px below the horizon: Z = fy * 1.65 / 72.146 = 16.5 m.
    v = KITTI.cy + 72.146
    out = ground(dets([[700.0, 150.0, 760.0, v]]), KITTI, FRAME)
    z = KITTI.fy * 1.65 / 72.146
    assert out.depth_m[0] == pytest.approx(z, rel=1e-5)
    assert out.lateral_m[0] == pytest.approx((730.0 - KITTI.cx) * z / KITTI.fx, rel=1e-5)
    y = 1.65  # the back-projected bottom point lies on the ground, camera height below
    x = out.lateral_m[0]
    assert out.distance_m[0] == pytest.approx(np.sqrt(x**2 + y**2 + z**2), rel=1e-5)
    assert out.method == "ground" and not out.truncated[0]


def test_ground_camera_height_and_pitch() -> None:
    low = GroundDistance(camera_height_m=1.2)
    z, _ = low.depth(np.array([KITTI.cy + 60.0]), KITTI)
    assert z[0] == pytest.approx(KITTI.fy * 1.2 / 60.0)
    # Pitched down by 1 degree: the horizon moves up, the same row is farther from it.
    pitched = GroundDistance(pitch_rad=np.radians(1.0))
    assert pitched.horizon_row(KITTI) == pytest.approx(KITTI.cy - KITTI.fy * np.tan(np.radians(1)))
    zp, _ = pitched.depth(np.array([KITTI.cy + 60.0]), KITTI)
    assert zp[0] < KITTI.fy * 1.65 / 60.0


def test_ground_uncertainty_grows_towards_horizon() -> None:
    method = GroundDistance()
    gaps = np.array([150.0, 60.0, 20.0, 8.0, 2.0])
    z, rel = method.depth(KITTI.cy + gaps, KITTI)
    assert np.all(np.diff(rel) > 0)  # relative std rises as the gap shrinks
    assert np.all(np.diff(z * rel) > 0)  # and the std in metres even faster
    sigma_v = np.hypot(method.pixel_sigma, KITTI.fy * method.pitch_sigma_rad)
    expect = np.hypot(sigma_v / 20.0, method.height_sigma_m / method.camera_height_m)
    assert rel[2] == pytest.approx(expect)
    # At or above the horizon there is no ground contact to range.
    z_up, rel_up = method.depth(np.array([KITTI.cy, KITTI.cy - 5.0]), KITTI)
    assert np.isnan(z_up).all() and np.isinf(rel_up).all()


def test_ground_bottom_cut_box_has_no_trusted_depth() -> None:
    out = ground(dets([[0.0, 200.0, 300.0, 374.0], [500.0, 160.0, 540.0, 171.0]]), KITTI, FRAME)
    assert out.truncated[0] and np.isinf(out.depth_std_m[0])
    assert (
        np.isnan(out.depth_m[1]) and np.isnan(out.depth_std_m[1]) and np.isnan(out.depth_hi_m[1])
    )  # above the horizon


# --- features ------------------------------------------------------------------------------


def test_features_do_not_depend_on_resolution() -> None:
    xyxy = np.array([[400.0, 180.0, 470.0, 230.0], [0.0, 190.0, 300.0, 374.0]])
    cls = np.array([0, 2])
    full = box_features(xyxy, cls, KITTI, FRAME)
    half = Intrinsics(KITTI.fx / 2, KITTI.fy / 2, KITTI.cx / 2, KITTI.cy / 2)
    # The cut flags differ by a pixel of margin at half size; the geometry does not.
    halved = box_features(xyxy / 2, cls, half, (621, 187.5), cuts=border_cuts(xyxy, FRAME))
    assert full.shape == (2, N_FEATURES) == (2, len(FEATURE_NAMES))
    np.testing.assert_allclose(halved, full, atol=1e-5)
    assert full[1, FEATURE_NAMES.index("cut_left")] == 1
    assert full[1, FEATURE_NAMES.index("cut_bottom")] == 1
    assert full[0, 8:12].sum() == 0
    assert full[1, FEATURE_NAMES.index("is_truck")] == 1


def test_class_names_map_to_kitti_classes() -> None:
    assert CLASSES[class_index("car")] == "Car"
    assert CLASSES[class_index("Person")] == "Pedestrian"
    assert CLASSES[class_index("bicycle")] == "Cyclist"
    assert CLASSES[class_index("traffic light")] == "Misc"


# --- KITTI label reader --------------------------------------------------------------------


def test_load_object_labels_with_drives_and_frame_sizes() -> None:
    boxes = load_kitti_boxes(DATA / "object")
    assert len(boxes) == 3 + 4 + 6  # non-DontCare objects of 000001, 000006, 000008
    first = boxes[boxes.frame == "object/000001"]
    assert first.drive[0] == "2011_09_26_drive_0101_sync"
    assert tuple(first.frame_w[:1]) == (1242,) and first.depth_m[0] == pytest.approx(69.44)
    size_0929 = boxes[boxes.frame == "object/000006"]
    assert (size_0929.frame_w[0], size_0929.frame_h[0]) == (1238, 374)
    assert kitti_frame_size(700.0, 640.0, 360.0) == (1280, 720)  # unknown camera: 2 cx, 2 cy


def test_load_tracking_labels() -> None:
    boxes = load_kitti_boxes(DATA / "tracking")
    assert set(boxes.drive) == {"2011_09_26_drive_0011_sync"}
    assert set(boxes.frame) <= {f"tracking/0002/{k:06d}" for k in range(3)}
    assert (boxes.depth_m > 0).all()


def test_holdout_is_by_drive_and_stable() -> None:
    drives = np.array(["a", "b", "a", "c", "b"] * 3)
    held = is_holdout(drives, 0.5, seed=3)
    for d in "abc":
        assert len(set(held[drives == d])) == 1  # a drive is never split
    np.testing.assert_array_equal(held, is_holdout(drives[::-1], 0.5, seed=3)[::-1])
    np.testing.assert_array_equal(is_holdout(drives), drive_folds(drives) == 0)


def test_missing_label_folder_is_a_user_error(tmp_path: Path) -> None:
    with pytest.raises(MonodistError, match="label_2"):
        load_kitti_boxes(tmp_path)


# --- learned -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def learned() -> LearnedDistance:
    return LearnedDistance()


def test_shipped_model_is_small_and_carries_its_spec(learned: LearnedDistance) -> None:
    model = default_model_path()
    assert model.is_file() and model.stat().st_size < 64_000
    learned._load()
    assert learned.metadata["classes"] == list(CLASSES)
    assert learned.metadata["feature_names"] == list(FEATURE_NAMES)
    assert "fusion" in learned.metadata


@pytest.mark.parametrize("frame", ["000001", "000006", "000008"])
def test_learned_depths_are_plausible(learned: LearnedDistance, frame: str) -> None:
    boxes, k, wh, depth = labelled_cars(frame)
    out = learned(boxes, k, wh)
    assert out.method == "learned"
    assert np.isfinite(out.depth_m).all() and (out.depth_std_m > 0).all()
    whole = ~out.truncated
    # Whole cars: within 20 % (the model's held-out abs_rel is about 6 %); cut ones within 2x.
    np.testing.assert_allclose(out.depth_m[whole], depth[whole], rtol=0.2)
    ratio = out.depth_m[~whole] / depth[~whole]
    assert ((ratio > 0.5) & (ratio < 2.0)).all()
    # The model knows that boxes cut by the border are harder.
    log_std = out.data["depth_log_std"]
    if (~whole).any():
        assert log_std[~whole].mean() > 2 * log_std[whole].mean()


def test_learned_session_is_made_once(learned: LearnedDistance) -> None:
    session = learned._load()
    learned(dets([[600.0, 180.0, 650.0, 215.0]]), KITTI, FRAME)
    assert learned._load() is session
    assert learned(Detections.empty(NAMES), KITTI, FRAME).depth_m.shape == (0,)


def test_learned_session_runs_in_the_calling_thread(learned: LearnedDistance) -> None:
    # no thread pool of its own beside the detector's (monodist.runtime.session_options)
    options = learned._load().get_session_options()
    assert (options.intra_op_num_threads, options.inter_op_num_threads) == (1, 1)
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"


def test_missing_model_is_a_user_error(tmp_path: Path) -> None:
    method = LearnedDistance(tmp_path / "nope.onnx")
    with pytest.raises(MonodistError, match="not found"):
        method(dets([[600.0, 180.0, 650.0, 215.0]]), KITTI, FRAME)


# --- fused ---------------------------------------------------------------------------------


def test_fuse_log_inverse_variance() -> None:
    cal = FusionCalibration({"a": CueCalibration(0.1, 1.0), "b": CueCalibration(0.0, 2.0)}, 1.0)
    cues = {
        "a": (np.array([1.1, 1.1, 0.0]), np.array([0.1, np.inf, np.inf])),
        "b": (np.array([2.0, 2.0, 0.0]), np.array([0.1, 0.1, np.inf])),
    }
    log_z, std = fuse_log(cues, cal)
    # Box 0: a (bias removed: 1.0, sigma 0.1) and b (2.0, sigma 0.2) weigh 4:1.
    assert log_z[0] == pytest.approx((4 * 1.0 + 2.0) / 5)
    assert std[0] == pytest.approx(1 / np.sqrt(100 + 25))
    assert log_z[1] == pytest.approx(2.0) and std[1] == pytest.approx(0.2)  # a is switched off
    assert np.isnan(log_z[2]) and np.isinf(std[2])  # no cue left


def test_fused_handles_truncated_boxes(learned: LearnedDistance) -> None:
    fused = FusedDistance(learned=learned)
    boxes, k, wh, depth = labelled_cars("000008")  # three of six cars cut by the border
    out = fused(boxes, k, wh)
    assert out.method == "fused"
    cut = out.truncated
    assert cut.sum() == 3 and np.isfinite(out.depth_m).all()
    cues = fused.cues(boxes.xyxy.astype(np.float64), np.zeros(len(boxes), np.int64), k, wh)
    # All three are cut at the bottom: no trusted height, no ground contact; learned remains.
    assert np.isinf(cues["pinhole"][1][cut]).all() and np.isinf(cues["ground"][1][cut]).all()
    assert np.isfinite(cues["pinhole"][1][~cut]).all()
    assert np.isfinite(out.depth_std_m[cut]).all()
    # Whole cars within 20 %; every car within 3 of its own stds (log depth).
    np.testing.assert_allclose(out.depth_m[~cut], depth[~cut], rtol=0.2)
    log_err = np.abs(np.log(out.depth_m / depth))
    assert (log_err < 3 * out.data["depth_log_std"]).all()
    assert out.data["depth_log_std"][cut].mean() > 2 * out.data["depth_log_std"][~cut].mean()


def test_fused_without_learned_cue_falls_back_to_geometry(learned: LearnedDistance) -> None:
    cal = FusionCalibration(
        {
            "pinhole": CueCalibration(0.0, 1.0),
            "ground": CueCalibration(0.0, 1.0),
            "learned": CueCalibration(0.0, float("inf")),
        }
    )
    fused = FusedDistance(learned=learned, calibration=cal)
    v = KITTI.cy + 72.146  # ground says 16.5 m
    h = KITTI.fy * 1.527 / 16.5  # and so does a car-height box
    out = fused(dets([[700.0, v - h, 760.0, v]]), KITTI, FRAME)
    assert out.depth_m[0] == pytest.approx(16.5, rel=1e-3)
    assert out.depth_std_m[0] < 16.5 * 0.09  # two agreeing cues beat the prior's 9 % alone


def test_runtime_modules_never_import_torch() -> None:
    code = (
        "import sys, numpy as np\n"
        "from monodist.camera import Intrinsics\n"
        "from monodist.detections import Detections\n"
        "from monodist.depth import fused, ground, learned, metrics, features, dataset\n"
        "d = Detections(np.array([[600., 180., 650., 215.]]), [1.0], [0], ('car',))\n"
        "k = Intrinsics(721.5, 721.5, 609.6, 172.9)\n"
        "assert np.isfinite(fused.fused(d, k, (1242, 375)).depth_m).all()\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.fixture(scope="module")
def small_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A two-epoch regressor trained on the fixtures (needs torch)."""
    pytest.importorskip("torch")
    from monodist.train.distance_regressor import RegressorConfig, train_distance

    out = tmp_path_factory.mktemp("regressor") / "model.onnx"
    cfg = RegressorConfig(epochs=2, batch_size=64, holdout_fraction=0.0, hidden=(16, 16))
    report = train_distance([DATA / "object", DATA / "tracking"], out, cfg, log=lambda _: None)
    assert report.n_train_boxes > 20 and report.n_train_rows > report.n_train_boxes
    return out


def test_train_distance_smoke(small_model: Path) -> None:
    """The run writes an ONNX the runtime loads and a model card."""
    assert small_model.with_suffix(".json").is_file()
    method = LearnedDistance(small_model)
    result = method(dets([[600.0, 180.0, 650.0, 215.0]]), KITTI, FRAME)
    assert np.isfinite(result.depth_m).all() and method.metadata["feature_version"] == 1


def test_get_method_takes_a_trained_regressor(small_model: Path) -> None:
    boxes = dets([[600.0, 180.0, 650.0, 215.0], [100.0, 150.0, 300.0, 300.0]])
    mine = LearnedDistance(small_model)(boxes, KITTI, FRAME).depth_m
    learned = get_method("learned", model_path=small_model)
    np.testing.assert_allclose(learned(boxes, KITTI, FRAME).depth_m, mine)
    shipped = get_method("learned")(boxes, KITTI, FRAME).depth_m
    assert not np.allclose(mine, shipped)  # two epochs on 30 boxes: not the shipped model
    fused = get_method("fused", 1.3, small_model)
    assert isinstance(fused, FusedDistance)
    assert fused.learned.model_path == small_model and fused.ground.camera_height_m == 1.3
    assert np.isfinite(fused(boxes, KITTI, FRAME).depth_m).all()
    # pinhole and ground use no regressor: the same functions with or without one.
    assert get_method("pinhole", model_path=small_model) is get_method("pinhole")


def test_bad_regressor_file_fails_when_the_method_is_made(tmp_path: Path) -> None:
    bad = tmp_path / "notes.onnx"
    bad.write_text("not a model")
    with pytest.raises(MonodistError, match="cannot load distance model") as err:
        get_method("fused", model_path=bad)
    assert str(bad) in str(err.value)


def test_cli_distance_model_option(small_model: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from monodist.cli import app

    runner = CliRunner()
    out = tmp_path / "eval.json"
    data = Path(__file__).parent / "data" / "kitti"
    args = ["eval", "--data", str(data), "--gt-boxes", "-q", "--json", str(out)]
    result = runner.invoke(app, [*args, "--distance-model", str(small_model)])
    assert result.exit_code == 0, result.output
    assert json.loads(out.read_text())["config"]["distance_model"] == str(small_model)
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00" * 16)
    result = runner.invoke(app, [*args, "--distance-model", str(bad)])
    assert result.exit_code == 2 and str(bad) in result.output
    assert "Traceback" not in result.output and len(result.output.strip().splitlines()) == 1
    detect = [
        "detect",
        str(data / "image_2"),
        "--calib",
        str(data / "calib"),
        "--out",
        str(tmp_path),
    ]
    result = runner.invoke(app, [*detect, "--distance", "pinhole", "--distance-model", str(bad)])
    assert result.exit_code == 2 and "learned or fused" in result.output


def test_train_distance_calibrates_the_intervals_it_can(small_model: Path, tmp_path: Path) -> None:
    """The fixtures' 30 boxes are too few for the default 40 per regime: the model keeps the
    Gaussian fallback (with its notice); with enough boxes the intervals go into its metadata."""
    import shutil

    from monodist.depth.dataset import LabelBoxes, load_kitti_boxes
    from monodist.train.distance_regressor import calibrate_intervals

    assert (
        "intervals" not in LearnedDistance(small_model)._load().get_modelmeta().custom_metadata_map
    )
    model = shutil.copy(small_model, tmp_path / "calibrated.onnx")
    boxes = LabelBoxes.concat(load_kitti_boxes(DATA / d) for d in ("object", "tracking"))
    calibrate_intervals(Path(model), boxes, np.zeros(len(boxes), bool), min_count=5)
    method = LearnedDistance(model)
    assert method.intervals("learned").calibrated and method.intervals("fused").calibrated
    out = method(dets([[600.0, 180.0, 650.0, 215.0]]), KITTI, FRAME)
    assert out.depth_lo_m[0] <= out.depth_m[0] <= out.depth_hi_m[0]
