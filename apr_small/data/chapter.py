"""The dataset a chapter uses for a scene: synthetic, or a real copy when one is configured."""

from __future__ import annotations

import os

from ..scenes import list_scenes
from .real import CambridgeLandmarks, SevenScenes
from .synthetic import SyntheticScene

#: synthetic scene -> (environment variable, real scene) used when the variable is set
REAL_SCENE_MAP = {
    "office": ("APR_SEVEN_SCENES", "office"),
    "fire": ("APR_SEVEN_SCENES", "fire"),
    "stairs": ("APR_SEVEN_SCENES", "stairs"),
    "heads": ("APR_SEVEN_SCENES", "heads"),
    "street": ("APR_CAMBRIDGE", "ShopFacade"),
    "dynamic": ("APR_CAMBRIDGE", "KingsCollege"),
}


def load_scene_for_chapter(name: str, split: str, image_size=64, **kw):
    """The dataset a chapter uses for scene ``name``: synthetic unless a real copy is configured.

    With ``APR_SEVEN_SCENES=/path/to/7scenes`` the indoor scenes (office, fire, stairs, heads)
    load the real 7-Scenes scene of the same name; with ``APR_CAMBRIDGE=/path`` ``street``
    loads ShopFacade and ``dynamic`` KingsCollege (pedestrians, changing light). ``**kw``
    goes to :class:`SyntheticScene` only, except ``augment`` (an item augmentation such as
    :class:`~apr_small.data.augment.RollAugment`), which a real dataset applies too.
    """
    if name not in REAL_SCENE_MAP:
        raise ValueError(f"unknown scene {name!r}; known scenes: {', '.join(list_scenes())}")
    env, real = REAL_SCENE_MAP[name]
    root = os.environ.get(env)
    if root:
        cls = SevenScenes if env == "APR_SEVEN_SCENES" else CambridgeLandmarks
        return cls(root, real, split, image_size=image_size, augment=kw.get("augment"))
    return SyntheticScene(name, split, image_size=image_size, **kw)
