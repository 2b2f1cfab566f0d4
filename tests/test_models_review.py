from app.models.review import ShotRow, _time_text


def test_shot_times_read_as_times_of_day_whatever_the_camera_gives():
    # a Unix time (the simulated camera), an EXIF string, an ISO stamp
    assert _time_text(86400 + 3661.7) == "1970-01-02 01:01:01+00:00"
    assert ShotRow(id="0", name="a", time=_time_text(3661.7)).cell("time") == "01:01:01"
    assert ShotRow(id="0", name="a", time=_time_text("2026:01:01 10:00:32")).cell("time") == (
        "10:00:32"
    )
    assert ShotRow(id="0", name="a", time=_time_text("2026-01-01T10:00:32")).cell("time") == (
        "10:00:32"
    )
    assert _time_text(None) == ""
