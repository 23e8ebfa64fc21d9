"""The camera-path editor: keyframes saved in the dataset's frame as the camera-path JSON that
`ngp render --path file` reads back to the same poses and timing; file names cannot leave
RUN/camera_paths; the editor's buttons driven over the websocket as the page does, with every bad
value answered by a message to that client."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from viewer_support import ViserClient, wait
from viewer_support import make_rig as ring_rig

from ngpkit.cameras import Normalization
from ngpkit.cameras.path_file import load_camera_path
from ngpkit.viewer.camera import ViewError, viser_pose
from ngpkit.viewer.keyframes import KeyframePath, check_output, path_file, save_path


def make_rig():
    """Six cameras around the centre of a method frame reached by a rotation, scale and offset."""
    norm = Normalization(scale=0.25, offset=(0.5, 0.4, 0.6),
                         rotation=tuple(map(tuple, Rotation.from_euler("zyx", [30, 10, -20], degrees=True).as_matrix())))
    return ring_rig(norm=norm, center=(0.5, 0.4, 0.6), radius=1.0)


def test_saved_keyframes_render_through_the_same_poses(tmp_path):
    rig = make_rig()
    path = KeyframePath(seconds=1.5)
    keys = [rig.c2w()[0], rig.c2w()[2], rig.c2w()[4]]
    for k, c2w in enumerate(keys):
        path.add(c2w, 40.0 + 5 * k)
    target = save_path(tmp_path, "orbit-1", path, rig, fps=10, width=64, height=48)
    assert target == tmp_path / "camera_paths" / "orbit-1.json"
    doc = json.loads(target.read_text())
    assert doc["fps"] == 10 and doc["width"] == 64 and [f["time"] for f in doc["frames"]] == [0.0, 1.5, 3.0]
    world = np.array(doc["frames"][1]["c2w"])
    np.testing.assert_allclose(rig.normalization.apply_to_c2w(torch.tensor(world)).numpy(), keys[1],
                               atol=1e-9)  # the file is in the dataset's frame
    cams, fps = load_camera_path(target, rig)
    assert fps == 10 and len(cams) == 31 and int(cams.width[0]) == 64 and int(cams.height[0]) == 48
    for k, frame in enumerate((0, 15, 30)):  # frames at the keyframe times are the keyframes
        np.testing.assert_allclose(cams.c2w[frame].double().numpy(), keys[k], atol=1e-5)
        fov = 2 * math.degrees(math.atan(0.5 * 48 / float(cams.fy[frame])))
        assert fov == pytest.approx(40.0 + 5 * k, abs=1e-3)
    mid, fov = path.pose_at(0.7)  # the editor's preview follows the frames render makes (frame 7: 0.7 s)
    np.testing.assert_allclose(mid, cams.c2w[7].double().numpy(), atol=1e-5)
    assert fov == pytest.approx(2 * math.degrees(math.atan(0.5 * 48 / float(cams.fy[7]))), abs=1e-3)


@pytest.mark.parametrize("name", ["../evil", "/etc/passwd", "a/b", "a\\b", "", " ", ".hidden", "x" * 80, "a..b",
                                  "name with space", "tab\tname"])
def test_file_names_cannot_leave_the_folder(tmp_path, name):
    with pytest.raises(ViewError, match="file name"):
        path_file(tmp_path, name)


def test_good_file_names_and_output_checks(tmp_path):
    assert path_file(tmp_path, "my-path.json") == tmp_path / "camera_paths" / "my-path.json"
    assert path_file(tmp_path, "v2_final") == tmp_path / "camera_paths" / "v2_final.json"
    for fps, w, h, what in ((0, 64, 64, "fps"), (float("nan"), 64, 64, "fps"), (1e9, 64, 64, "fps"),
                            (30, 100000, 64, "width"), (30, 64, 0, "height"), (30, 64.5, 64, "width")):
        with pytest.raises(ViewError, match=what):
            check_output(fps, w, h)
    with pytest.raises(ViewError, match="at least one keyframe"):
        KeyframePath().document(make_rig(), 30, 64, 64)


@pytest.fixture
def editor(tmp_path):
    import contextlib
    import io

    import viser

    from ngpkit.viewer.editor import PathEditor

    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    rig = make_rig()
    ed = PathEditor(server, rig, tmp_path / "run", 0.05)
    yield ed, rig, f"http://127.0.0.1:{server.get_port()}/"
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()


def _camera_arrived(server, position) -> bool:
    """Whether the server holds `position` as its one client's camera (the message was handled)."""
    clients = list(server.get_clients().values())
    return len(clients) == 1 and np.allclose(clients[0].camera.position, position, atol=1e-6)


def test_editor_buttons_over_the_websocket(editor):
    """Each button press follows the message it depends on (a camera, a value) once the server
    holds it: the test waits for that state, not for a time."""
    ed, rig, url = editor
    client = ViserClient(url)
    try:
        for k in (0, 3):
            wxyz, position = viser_pose(rig.c2w()[k])
            client.send_camera(wxyz, position, math.radians(45.0), 300, 200)
            wait(lambda p=position: _camera_arrived(ed.server, p), what=f"camera {k} at the server")
            client.click("Add keyframe")
            wait(lambda k=k: len(ed.path.keyframes) == k // 3 + 1, what=f"keyframe {k}")
        np.testing.assert_allclose(ed.path.keyframes[1].c2w, rig.c2w()[3], atol=1e-6)
        assert ed.path.keyframes[1].fov_y_deg == pytest.approx(45.0)
        wait(lambda: ed.summary.content == "2 keyframes, 2.0 s" and len(ed._drawn) == 3,  # two frustums, the line
             what="the drawn path")
        client.click("Save camera path")
        saved = ed.run_dir / "camera_paths" / "path.json"
        wait(saved.is_file, what="the saved file")
        cams, _ = load_camera_path(saved, rig)
        np.testing.assert_allclose(cams.c2w[-1].double().numpy(), rig.c2w()[3], atol=1e-5)
        wait(lambda: any("ngp render" in n for n in client.notifications()), what="the saved message")

        client.set_value("File name", "../../outside")  # a crafted name: refused, nothing written outside
        wait(lambda: ed.name.value == "../../outside", what="the crafted name at the server")
        client.click("Save camera path")
        wait(lambda: any("file name may hold" in n for n in client.notifications()), what="the name error")
        assert not (ed.run_dir.parent / "outside.json").exists()
        client.set_value("Seconds per keyframe", 1e9)  # beyond the element's max: refused, the path keeps its timing
        wait(lambda: any("seconds per keyframe must lie" in n for n in client.notifications()), what="the range error")
        assert ed.path.seconds == 2.0
        client.set_value("Width", 100000)
        wait(lambda: ed.width.value == 100000, what="the width at the server")
        client.click("Save camera path")
        wait(lambda: any("width must lie" in n for n in client.notifications()), what="the width error")
        client.set_value("Width", 64)
        (saved.parent / "second.json").mkdir()  # the file cannot be written (even by root): a message
        client.set_value("File name", "second")
        wait(lambda: ed.width.value == 64 and ed.name.value == "second", what="the width and name at the server")
        client.click("Save camera path")
        wait(lambda: any("second.json: cannot write" in n for n in client.notifications()), what="the write error")
        client.click("Remove last keyframe")
        wait(lambda: len(ed.path.keyframes) == 1, what="removal")
        client.click("Clear keyframes")
        wait(lambda: not ed.path.keyframes and ed.summary.content == "0 keyframes, 0.0 s", what="clearing")
    finally:
        client.close()

