"""Paths a session names or holds that are not what they should be: refused, naming them."""

from __future__ import annotations

import pytest

from processing.core.errors import InputError, SessionError
from processing.formats.archives import npz_member_headers
from processing.store.session import Session


@pytest.mark.parametrize("key", ["reference_photo", "flat_field_photo"])
@pytest.mark.parametrize("value", ["../../etc/passwd", "/etc/passwd", "calibration/../../x.jpg"])
def test_a_photo_setting_must_stay_inside_the_session(tmp_path, key, value):
    with Session.create(tmp_path / "s") as s:
        with pytest.raises(SessionError, match=f"{key} must be a path inside the session folder"):
            s.set_setting(key, value)
        s.set_setting(key, "calibration/flatfield/ff.jpg")  # inside: as the application stores it
        assert s.settings[key] == "calibration/flatfield/ff.jpg"


def test_a_session_path_that_is_a_file_says_so(tmp_path):
    path = tmp_path / "s"
    path.write_text("not a folder")
    with pytest.raises(SessionError, match=r"is not a session folder \(a file, not a folder\)"):
        Session.open(path)
    with pytest.raises(SessionError, match=r"\(no such folder\)"):
        Session.open(tmp_path / "missing")


@pytest.mark.parametrize("sub", ["shots", "derived", "export"])
def test_a_file_where_a_session_folder_belongs_is_named(tmp_path, sub):
    root = tmp_path / "s"
    Session.create(root).close()
    (root / sub).rmdir()
    (root / sub).write_bytes(b"in the way")
    for readonly in (False, True):
        with pytest.raises(SessionError, match=f"is a file where the session keeps its {sub}"):
            Session.open(root, readonly=readonly)
    assert (root / sub).read_bytes() == b"in the way"  # left as it is


def test_an_npz_that_cannot_be_read_is_not_called_damaged(tmp_path):
    folder = tmp_path / "measured.npz"
    folder.mkdir()  # a folder where the file should be: the system's reason, not "damaged"
    with pytest.raises(InputError, match="cannot be read: Is a directory") as err:
        npz_member_headers(folder)
    assert err.value.path == folder
