"""The dataset a chapter uses for a scene: synthetic, or a real copy when one is configured."""

from __future__ import annotations

from pathlib import Path

from ..config import REAL_DATASETS, real_root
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


def load_scene_for_chapter(name: str, split: str, image_size=64, depth: bool = True, **kw):
    """The dataset a chapter uses for scene ``name``: synthetic unless a real copy is configured.

    With ``APR_SEVEN_SCENES=/path/to/7scenes`` the indoor scenes (office, fire, stairs, heads)
    load the real 7-Scenes scene of the same name; with ``APR_CAMBRIDGE=/path`` ``street``
    loads ShopFacade and ``dynamic`` KingsCollege (pedestrians, changing light). ``**kw``
    goes to :class:`SyntheticScene` only, except ``augment`` (an item augmentation such as
    :class:`~apr_small.data.augment.RollAugment`), which a real dataset applies too: a real
    split is the one its files list, whatever ``n_seq`` or ``frames_per_seq`` say (a chapter
    that varies them asks :func:`apr_small.course.experiments.real_source` first). ``depth``:
    whether a real 7-Scenes copy loads its depth maps (``False`` for a model that takes RGB only:
    they are then neither checked nor read); a synthetic scene always renders depth.
    """
    if name not in REAL_SCENE_MAP:
        raise ValueError(f"unknown scene {name!r}; known scenes: {', '.join(list_scenes())}")
    real = real_scene(name)
    if real is not None:
        env, root, scene = real
        if env == "APR_SEVEN_SCENES":
            return SevenScenes(root, scene, split, image_size=image_size, augment=kw.get("augment"), depth=depth)
        return CambridgeLandmarks(root, scene, split, image_size=image_size, augment=kw.get("augment"))
    return SyntheticScene(name, split, image_size=image_size, **kw)


def real_scene(name: str) -> tuple[str, Path, str] | None:
    """``(environment variable, root, real scene)`` when a real copy replaces the synthetic
    scene ``name`` (:data:`REAL_SCENE_MAP`, :func:`apr_small.config.real_root`), else None."""
    env, real = REAL_SCENE_MAP.get(name, (None, None))
    if env is None:
        return None
    dataset = next(k for k, v in REAL_DATASETS.items() if v == env)
    root = real_root(dataset)
    return None if root is None else (env, root, real)
