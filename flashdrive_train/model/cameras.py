"""PhysicalAI-AV's seven cameras, the index NVIDIA's code gives each, and Alpamayo 1.5's display names.

The index is what Alpamayo's loader puts in ``camera_indices`` (NVlabs/alpamayo1.5
``load_physical_aiavdataset.py``, ``camera_name_to_index``); it orders the views of a window and is
what Alpamayo 1.5's prompt turns into a camera display name (``helper.CAMERA_DISPLAY_NAMES``).
"""

from __future__ import annotations

from collections.abc import Sequence

# In index order: CAMERAS[i] has index i.
CAMERAS: tuple[str, ...] = (
    "camera_cross_left_120fov",
    "camera_front_wide_120fov",
    "camera_cross_right_120fov",
    "camera_rear_left_70fov",
    "camera_rear_tele_30fov",
    "camera_rear_right_70fov",
    "camera_front_tele_30fov",
)
CAMERA_INDEX: dict[str, int] = {name: i for i, name in enumerate(CAMERAS)}


def camera_indices(names: Sequence[str]) -> tuple[int, ...]:
    """The dataset camera index of each name; an unknown name is an error listing the seven."""
    unknown = [n for n in names if n not in CAMERA_INDEX]
    if unknown:
        raise ValueError(
            f"cameras {unknown} are not PhysicalAI-AV cameras; expected names from {list(CAMERAS)}"
        )
    return tuple(CAMERA_INDEX[n] for n in names)


def in_index_order(names: Sequence[str]) -> tuple[str, ...]:
    """``names`` sorted by camera index, as NVIDIA's loader stacks the views; names that are not
    PhysicalAI-AV cameras (a custom source's) keep their order, after the known ones."""
    return tuple(sorted(names, key=lambda n: CAMERA_INDEX.get(n, len(CAMERAS))))


# alpamayo1_5 helper.py CAMERA_DISPLAY_NAMES, by camera index
CAMERA_DISPLAY_NAMES: dict[int, str] = {
    0: "Front left camera",
    1: "Front camera",
    2: "Front right camera",
    3: "Rear left camera",
    4: "Rear camera",
    5: "Rear right camera",
    6: "Front telephoto camera",
}


def camera_label(camera: str) -> str:
    """``"Front left camera: "``: the text before a camera's first frame in Alpamayo 1.5's prompt.

    NVIDIA's loader falls back to index 0 for a name it does not know, which would label the camera
    "Front left camera" silently; here an unknown name is an error."""
    (index,) = camera_indices([camera.lower()])
    return f"{CAMERA_DISPLAY_NAMES[index]}: "
