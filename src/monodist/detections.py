"""The one detections type every stage passes on: detector -> distance -> tracker -> sinks.

Arrays are in original-frame pixels. A stage never mutates a `Detections`; it returns a new one
with `dataclasses.replace` (or `with_fields`). Per-box fields that only some stages fill (distance,
track ids, ...) are NaN / -1 until filled, so a sink can always write every column.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

_FLOAT_FIELDS = ("distance_m", "depth_m", "lateral_m", "depth_std_m", "depth_lo_m", "depth_hi_m")


def _nan(n: int) -> np.ndarray:
    return np.full(n, np.nan, dtype=np.float32)


@dataclass(frozen=True, eq=False)
class Detections:
    """N boxes of one frame.

    xyxy: (N, 4) float32 corners in frame pixels. score: (N,) float32 in [0, 1].
    class_id: (N,) int64 indices into `names`. distance_m / depth_m / lateral_m / depth_std_m:
    (N,) float32, NaN until a distance method fills them (depth is the camera Z axis, lateral the
    X axis, distance the Euclidean norm). depth_lo_m / depth_hi_m: (N,) float32, the ends of the
    method's calibrated 90 % interval for the depth (monodist.depth.interval); the distance
    interval is the same ratio of distance_m (`distance_lo_m`, `distance_hi_m`), since lateral and
    vertical offsets scale with the depth along the box's ray. truncated: (N,) bool, box touches
    the image border.
    method: name of the distance method that filled the distance fields. data: extra per-box
    arrays of length N (e.g. "track_id"), carried through slicing.
    """

    xyxy: np.ndarray
    score: np.ndarray
    class_id: np.ndarray
    names: tuple[str, ...]
    distance_m: np.ndarray | None = None
    depth_m: np.ndarray | None = None
    lateral_m: np.ndarray | None = None
    depth_std_m: np.ndarray | None = None
    depth_lo_m: np.ndarray | None = None
    depth_hi_m: np.ndarray | None = None
    truncated: np.ndarray | None = None
    method: str = ""
    data: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # Normalise dtypes and fill optional fields so every instance has the same shape contract.
        set_ = object.__setattr__
        xyxy = np.asarray(self.xyxy, dtype=np.float32).reshape(-1, 4)
        n = len(xyxy)
        set_(self, "xyxy", xyxy)
        set_(self, "score", np.asarray(self.score, dtype=np.float32).reshape(-1))
        set_(self, "class_id", np.asarray(self.class_id, dtype=np.int64).reshape(-1))
        set_(self, "names", tuple(self.names))
        for name in _FLOAT_FIELDS:
            value = getattr(self, name)
            set_(
                self, name, _nan(n) if value is None else np.asarray(value, np.float32).reshape(-1)
            )
        trunc = self.truncated
        set_(self, "truncated", np.zeros(n, bool) if trunc is None else np.asarray(trunc, bool))
        set_(self, "data", {k: np.asarray(v) for k, v in self.data.items()})

        arrays = {"score": self.score, "class_id": self.class_id, "truncated": self.truncated}
        arrays |= {name: getattr(self, name) for name in _FLOAT_FIELDS}
        arrays |= {f"data[{k!r}]": v for k, v in self.data.items()}
        for name, arr in arrays.items():
            if len(arr) != n:
                raise ValueError(f"Detections.{name} has {len(arr)} entries, xyxy has {n}")
        if n and (self.class_id.min() < 0 or self.class_id.max() >= len(self.names)):
            raise ValueError(f"class_id outside 0..{len(self.names) - 1}")
        if n and not np.isfinite(self.xyxy).all():
            raise ValueError("Detections.xyxy holds NaN or inf")

    @classmethod
    def empty(cls, names: Sequence[str]) -> Detections:
        return cls(np.zeros((0, 4), np.float32), np.zeros(0), np.zeros(0, np.int64), tuple(names))

    def __len__(self) -> int:
        return len(self.xyxy)

    def __getitem__(self, index: int | slice | np.ndarray | Sequence[int]) -> Detections:
        """Select boxes by index, slice, integer array or boolean mask; always a Detections."""
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        return dataclasses.replace(
            self,
            xyxy=self.xyxy[index],
            score=self.score[index],
            class_id=self.class_id[index],
            truncated=self.truncated[index],
            data={k: v[index] for k, v in self.data.items()},
            **{name: getattr(self, name)[index] for name in _FLOAT_FIELDS},
        )

    @property
    def class_names(self) -> list[str]:
        return [self.names[i] for i in self.class_id]

    @property
    def width(self) -> np.ndarray:
        return self.xyxy[:, 2] - self.xyxy[:, 0]

    @property
    def height(self) -> np.ndarray:
        return self.xyxy[:, 3] - self.xyxy[:, 1]

    @property
    def distance_lo_m(self) -> np.ndarray:
        return self._distance_at(self.depth_lo_m)

    @property
    def distance_hi_m(self) -> np.ndarray:
        return self._distance_at(self.depth_hi_m)

    def _distance_at(self, depth: np.ndarray) -> np.ndarray:
        # distance / depth is fixed by the ray through the box's bottom centre
        with np.errstate(divide="ignore", invalid="ignore"):
            return (self.distance_m * (depth / self.depth_m)).astype(np.float32)

    def with_fields(self, **changes: object) -> Detections:
        """A copy with some fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)

    def with_data(self, **arrays: np.ndarray) -> Detections:
        """A copy with extra per-box arrays added to `data`."""
        return dataclasses.replace(self, data={**self.data, **arrays})
