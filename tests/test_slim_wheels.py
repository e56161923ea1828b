"""experiments/slim_wheels.py on hand-made wheels: what a GPU call's .whl keeps."""

import os
import zipfile

from experiments import slim_wheels as sw


def _wheel(path, members):
    with zipfile.ZipFile(path, "w") as z:
        for name, text in members.items():
            z.writestr(name, text)


def test_without_prefix_drops_the_members_and_their_record_lines(tmp_path):
    wheel = str(tmp_path / "mujoco_mjx-1.0-py3-none-any.whl")
    record = "mujoco/mjx/a.py,sha256=x,1\nmujoco/mjx/test_data/m.stl,sha256=y,2\n"
    _wheel(wheel, {"mujoco/mjx/a.py": "code", "mujoco/mjx/test_data/m.stl": "mesh",
                   "mujoco_mjx-1.0.dist-info/RECORD": record})
    assert sw.without_prefix(wheel, sw.MJX_TEST_DATA) == 1
    with zipfile.ZipFile(wheel) as z:
        assert sorted(z.namelist()) == ["mujoco/mjx/a.py", "mujoco_mjx-1.0.dist-info/RECORD"]
        assert z.read("mujoco/mjx/a.py") == b"code"
        assert z.read("mujoco_mjx-1.0.dist-info/RECORD") == b"mujoco/mjx/a.py,sha256=x,1\n"
    assert sw.without_prefix(wheel, sw.MJX_TEST_DATA) == 0  # nothing left to drop
    assert not os.path.exists(wheel + ".tmp")


def test_unused_wheels_go_and_only_the_hand_assets_stay(tmp_path):
    for name in ("brax-0.14.2-py3-none-any.whl", "tyro-1.0.17-py3-none-any.whl",
                 "braxish-1.0-py3-none-any.whl"):  # a prefix alone is not a match
        _wheel(str(tmp_path / name), {"x.py": ""})
    _wheel(str(tmp_path / "gymnasium_robotics-1.4.2-py3-none-any.whl"), {
        "gymnasium_robotics/__init__.py": "", "gymnasium_robotics/envs/assets/hand/a.xml": "",
        "gymnasium_robotics/envs/assets/fetch/b.xml": ""})
    assert sw.drop_unused(str(tmp_path)) == ["brax-0.14.2-py3-none-any.whl"]
    assert sw.keep_hand_assets(str(tmp_path)) == 2
    assert sorted(os.listdir(tmp_path)) == ["braxish-1.0-py3-none-any.whl", "gymnasium_robotics",
                                            "tyro-1.0.17-py3-none-any.whl"]
    assert os.path.exists(tmp_path / "gymnasium_robotics/envs/assets/hand/a.xml")
    assert not os.path.exists(tmp_path / "gymnasium_robotics/envs/assets/fetch")
    assert sw.keep_hand_assets(str(tmp_path)) == 0  # already done
