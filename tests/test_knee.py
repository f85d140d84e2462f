"""kneerig.knee: the one reader of a knee JSON file, behind ``--specimen``, ``--geometry`` and
``--stiffness``: the same bad file gives the same one-line error (and error class) from each.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from kneerig.testing import run
from tests.helpers import one_line_error


def _knee(reference: dict, tmp_path: Path, name: str, edit) -> Path:
    doc = json.loads(json.dumps({k: reference[k] for k in ("K_knee_rad", "acl", "cartilage")}))
    edit(doc)
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return path


# faults inside the acl/cartilage objects: every reader validates them through kneerig.knee
BAD_ELEMENTS = {
    "attachments coincide": lambda d: d["acl"].__setitem__(
        "tibia_attachment_mm", list(d["acl"]["femur_attachment_mm"])),
    "acl stiffness negative": lambda d: d["acl"].__setitem__("stiffness_N_per_mm", -1.0),
    "acl stiffness a string": lambda d: d["acl"].__setitem__("stiffness_N_per_mm", "23.4"),
    "attachment of 2 values": lambda d: d["acl"].__setitem__("femur_attachment_mm", [1.0, 2.0]),
    "attachment not finite": lambda d: d["acl"]["tibia_attachment_mm"].__setitem__(1, 1e400),
    "no contact points": lambda d: d["cartilage"].__setitem__("contact_points_tibia_mm", []),
    "cartilage stiffness missing": lambda d: d["cartilage"].pop("stiffness_N_per_mm"),
    "zero contact normal": lambda d: d["cartilage"].__setitem__(
        "contact_normals", [[0, 0, 1]] * (len(d["cartilage"]["contact_points_tibia_mm"]) - 1) + [[0, 0, 0]]),
}

# faults of the file's layout (a --geometry file needs no K_knee_rad, so its wording differs)
BAD_LAYOUT = {
    "cartilage missing": lambda d: d.pop("cartilage"),
    "acl not an object": lambda d: d.__setitem__("acl", [1, 2, 3]),
}

REFERENCE_REC = Path(__file__).resolve().parents[1] / "recordings" / "loch1992_reference.mcap"



def _argv(option: str, path: Path, tmp_path: Path) -> list:
    return {"--specimen": ["simulate", "--out", tmp_path / "x.mcap", "--specimen", path, "--rate", "20"],
            "--geometry": ["identify", REFERENCE_REC, "--geometry", path],
            "--stiffness": ["model", "cases", "--stiffness", path]}[option]


@pytest.mark.parametrize("fault", sorted(BAD_ELEMENTS))
def test_the_same_bad_knee_file_gives_the_same_error_from_every_reader(reference, tmp_path,
                                                                       fault):
    path = _knee(reference, tmp_path, "knee.json", BAD_ELEMENTS[fault])
    lines = {}
    for option in ("--specimen", "--geometry", "--stiffness"):
        code, _, err = run(*_argv(option, path, tmp_path))
        assert code == 2, (option, err)
        lines[option] = one_line_error(err)
        assert option in lines[option] and str(path) in lines[option], lines[option]
    assert not (tmp_path / "x.mcap").exists()
    # the same message, apart from the option that named the file
    texts = {line.replace(option, "OPTION") for option, line in lines.items()}
    assert len(texts) == 1, lines


@pytest.mark.parametrize("fault", sorted(BAD_LAYOUT))
def test_a_badly_laid_out_knee_file_is_the_same_kind_of_error_for_every_reader(reference, tmp_path, fault):
    from acquisition.specimen import SpecimenProperties
    from kneerig.errors import BadFileError
    from kneerig.knee import load_knee
    from reduction.identify import load_geometry_file

    path = _knee(reference, tmp_path, "knee.json", BAD_LAYOUT[fault])
    for read in (SpecimenProperties.from_file, load_geometry_file, load_knee):
        with pytest.raises(BadFileError) as info:
            read(str(path))
        assert type(info.value) is BadFileError and "\n" not in str(info.value)
    for option in ("--specimen", "--geometry", "--stiffness"):
        code, _, err = run(*_argv(option, path, tmp_path))
        line = one_line_error(err)
        assert code == 2 and option in line and ("acl" in line or "cartilage" in line), line

