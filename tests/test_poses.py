"""poses.csv as people write it: spreadsheets' byte-order marks, separators, headers, blanks."""

from __future__ import annotations

import codecs

import pytest
from ocnn_cli.models.poses import PosesError, read_poses

from ocnn_cli.video import TimedPoses


@pytest.mark.parametrize(
    "data",
    [
        codecs.BOM_UTF8 + b"name,x,y\r\np0.png,1.5,2\r\n",  # Excel's "CSV UTF-8"
        b"name, x, y\np0.png, 1.5, 2\n",  # spaces after the commas
        b"Name,X,Y\np0.png,1.5,2\n",  # a header in title case
        b"name;x;y\np0.png;1,5;2\n",  # a semicolon list with a decimal comma
        codecs.BOM_UTF16_LE + "name\tx\ty\r\np0.png\t1.5\t2\r\n".encode("utf-16-le"),
        b"name,x,y,room\np0.png,1.5,2,\n,,,\n\n",  # blank rows a spreadsheet leaves
    ],
)
def test_what_a_spreadsheet_writes_is_read(tmp_path, data):
    (tmp_path / "poses.csv").write_bytes(data)
    pose = read_poses(tmp_path / "poses.csv")["p0.png"]
    assert (pose.x, pose.y) == (1.5, 2.0)


def test_a_line_number_counts_blank_rows(tmp_path):
    (tmp_path / "poses.csv").write_text("name,x,y\n,,\np0.png,1,2\np1.png,one,2\n")
    with pytest.raises(PosesError, match=r"poses.csv:4: x='one' is not a number"):
        read_poses(tmp_path / "poses.csv")


@pytest.mark.parametrize(
    "data, message",
    [
        (b"file,posx,posy\np0.png,1,2\n", "missing column(s) name, x, y (the header has "
                                          "'file', 'posx', 'posy')"),
        (b"", "missing column(s) name, x, y (the header has nothing)"),
        (b"name,x,y,x\np0.png,1,2,3\n", "column(s) x appear more than once"),
        (b"name,x,y\np0.png,1,2,extra\n", "poses.csv:2: 4 fields, but the header has 3"),
        (b"name,x,y\ncaf\xe9.png,1,2\n", "poses.csv:2: byte 0xe9 is not UTF-8 text"),
    ],
)
def test_a_truly_wrong_file_says_what_was_found(tmp_path, data, message):
    (tmp_path / "poses.csv").write_bytes(data)
    with pytest.raises(PosesError) as caught:
        read_poses(tmp_path / "poses.csv")
    assert message in str(caught.value)


def test_a_video_poses_csv_from_a_spreadsheet(tmp_path):
    (tmp_path / "walk.csv").write_bytes(codecs.BOM_UTF8 + b"time_s; x; y\r\n0,5;1;2\r\n;;\r\n")
    pose = TimedPoses(tmp_path / "walk.csv").at(0.5, 0.1)
    assert pose is not None and (pose.x, pose.y) == (1.0, 2.0)
