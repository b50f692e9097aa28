"""The simulated data-collection conditions A-E (paper 001, IV-A/B): target photo, lighting, obscuration.

The paper's five runs varied the surgical target photo, the examination lamp's position and the
semi-opaque plastic laid over the target.  Here each dataset fixes:

- the target photo (four distinct photographs that ship with scikit-image: ihc, gravel, grass,
  chelsea; or a user's image file),
  optionally contrast-enhanced (CLAHE, as a surgeon's camera pipeline would) and its printed width;
- the examination lamp: its position relative to the target (the specular highlight on the wet target
  moves with the camera, at the mirror point of the lamp) and its glare strength and size; the
  renderer's light direction; exposure gain;
- obscuration: a plastic sheet (haze alpha over a fraction of the target), fluid-like patches, and a
  surgical instrument crossing the view in some frames;
- the wound's edge: retracted tissue standing above the target on one side, beyond a straight edge
  (its height, the edge's offset from the target centre and the side it lies on);
- per-frame camera effects: defocus and motion blur, sensor noise, JPEG compression.

Direction dependence (what makes some approach paths worse than others, as in the paper's trials): the
lamp's highlight sits where the lamp's mirror image meets the target plane, so it covers the target's
centre only for cameras near the lamp's mirror direction (``Dataset.with_lamp_mirroring`` puts the lamp
so that a chosen approach direction sees it centred along its whole approach; navigation trials use this
through ``params.nav_glare_direction``); the sheet and fluid are fixed on the target plane, so they cover
the same share of the target from every direction (measured: within +-4 percentage points over
+-10 deg), and blur, noise, JPEG and the instrument are per frame, independent of direction.  The wound's
edge stands above the target, so parallax makes it hide more of the target the more the camera leans
over the tissue and the closer it comes: from that side only a narrow strip of target stays in view, whose
keypoints lie near one line (the pose is poorly conditioned about it: what factor f2 measures), while from
the other side most of the target is seen.

Navigation trials (paper IV-D: "the localization target and lighting conditions were changed between
each trial") can run under a dataset's target photo and lamp only, ``Dataset.lighting_only``: no sheet,
fluid, instrument or settling blur (``params.nav_conditions``).

E is the hardest; A and B are the easiest.  The conditions were chosen to make the *baseline*
(unfiltered) errors span the paper's Table I baseline (median E_r about 1-12 deg, E_t 1-10 mm), looking
only at the baseline medians and the pose-return rate, never at the filtered results; how each was
chosen, with the probes' numbers, is in this plugin's README.md ("How the datasets were chosen").
``Dataset.with_changes`` and the session's ``[params.dataset_overrides.X]`` tables
change any field (names are checked).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Mapping

from surgapp.errors import ConfigError
from surgapp.validation import nearest

Range = tuple[float, float]


@dataclass(frozen=True)
class Dataset:
    """One data-collection condition.  Ranges are (low, high), drawn uniformly per frame."""

    name: str
    target: str                                    # texture source: "skimage:ihc" or an image path
    description: str = ""
    enhance: str = "none"                          # "none" | "clahe"
    width_m: float = 0.20                          # printed target width (m)
    # lighting
    light_direction: tuple[float, float, float] = (0.0, 0.0, -1.0)  # renderer light (towards the scene)
    lamp_position_m: tuple[float, float, float] = (0.25, 0.15, 0.7)  # lamp, approach frame (target centre, z up)
    glare_strength: float = 0.0                    # 0..1.5 peak added brightness of the specular highlight
    glare_radius_m: float = 0.02                   # highlight size on the target
    glare_spots: tuple[int, int] = (0, 0)          # extra small wet-surface reflections per frame
    gain: Range = (1.0, 1.0)                       # exposure gain per frame
    # obscuration
    haze_alpha: float = 0.0                        # plastic sheet opacity (0 = none)
    haze_coverage: float = 0.0                     # fraction of the target under the sheet
    haze_blur_px: float = 0.0                      # diffusion of what is seen through the sheet
    fluid_patches: int = 0                         # fluid-like patches on the target
    fluid_alpha: float = 0.0
    occluder_probability: float = 0.0              # an instrument crosses the view in this share of frames
    # the wound's edge: retracted tissue standing above the target on one side (fixed anatomy)
    wound_edge_height_m: float = 0.0               # height of the tissue margin above the target plane (0 = none)
    wound_edge_offset_m: float = 0.0               # its edge's signed distance from the target centre, along azimuth
    wound_edge_azimuth_deg: float = 0.0            # approach-frame direction (from +x toward +y) the tissue lies in
    # camera
    blur_sigma_px: Range = (0.0, 0.0)              # defocus
    motion_blur_px: Range = (0.0, 0.0)             # length of linear motion blur (robot settling)
    noise_sigma: Range = (0.0, 0.0)                # sensor noise, grey levels
    jpeg_quality: tuple[int, int] = (100, 100)     # 100 = no compression

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").isalnum():
            raise ConfigError(f"dataset name {self.name!r} must be a short alphanumeric label like 'A'")
        if self.enhance not in ("none", "clahe"):
            raise ConfigError(f"dataset {self.name}: enhance must be 'none' or 'clahe', got {self.enhance!r}")
        if not 0.02 <= self.width_m <= 1.0:
            raise ConfigError(f"dataset {self.name}: width_m {self.width_m} outside 0.02-1.0 m")
        for f in ("haze_alpha", "haze_coverage", "fluid_alpha", "occluder_probability"):
            if not 0.0 <= getattr(self, f) <= 1.0:
                raise ConfigError(f"dataset {self.name}: {f} must be in [0, 1], got {getattr(self, f)}")
        for f in ("gain", "blur_sigma_px", "motion_blur_px", "noise_sigma", "jpeg_quality", "glare_spots"):
            lo, hi = getattr(self, f)
            if lo > hi or lo < 0:
                raise ConfigError(f"dataset {self.name}: {f} must be (low, high) with 0 <= low <= high, got {(lo, hi)}")
        if not 1 <= self.jpeg_quality[0] <= 100 or self.jpeg_quality[1] > 100:
            raise ConfigError(f"dataset {self.name}: jpeg_quality must be within 1-100")
        if self.glare_strength < 0 or self.glare_radius_m <= 0:
            raise ConfigError(f"dataset {self.name}: glare_strength must be >= 0 and glare_radius_m > 0")
        if not 0.0 <= self.wound_edge_height_m <= 0.3:
            raise ConfigError(f"dataset {self.name}: wound_edge_height_m must be within 0-0.3 m (0 = no wound edge), "
                              f"got {self.wound_edge_height_m}")
        if abs(self.wound_edge_offset_m) > self.width_m:
            raise ConfigError(f"dataset {self.name}: wound_edge_offset_m {self.wound_edge_offset_m} m lies beyond the "
                              f"target (|offset| must be <= its width, {self.width_m} m)")

    def with_changes(self, changes: Mapping[str, Any]) -> "Dataset":
        """A copy with fields replaced; an unknown field names the nearest valid one."""
        valid = [f.name for f in fields(self)]
        conv: dict[str, Any] = {}
        for key, value in changes.items():
            if key not in valid:
                raise ConfigError(f"dataset {self.name}: unknown field {key!r}{nearest(key, valid)}; "
                                  f"valid: {', '.join(valid)}")
            conv[key] = tuple(value) if isinstance(value, list) else value
        try:
            return replace(self, **conv)
        except TypeError as exc:
            raise ConfigError(f"dataset {self.name}: {exc}") from None

    def to_json(self) -> dict:
        return asdict(self)

    def with_lamp_mirroring(self, theta_deg: float, phi_deg: float) -> "Dataset":
        """A copy with the lamp moved (at its own distance from the target) to the mirror image, through the
        target's normal, of the approach direction (theta, phi): a camera approaching the target along that
        direction then sees the lamp's specular highlight at the target's centre at every distance, while
        the other directions see it displaced toward or off the target's edge (direction-dependent glare)."""
        from .workspace import T_A_cam  # the approach directions' convention
        distance = float(sum(c * c for c in self.lamp_position_m) ** 0.5)
        lamp = T_A_cam(-theta_deg, -phi_deg, distance)[:3, 3]
        return replace(self, lamp_position_m=tuple(float(c) for c in lamp),
                       description=f"{self.description}; lamp mirrored onto approach ({theta_deg:g}, {phi_deg:g}) deg")

    def lighting_only(self) -> "Dataset":
        """The target photo and lighting of this dataset without its plastic sheet, fluid, instrument and
        settling blur: the conditions of the paper's navigation trials, which changed "the localization
        target and lighting conditions" between trials and stopped the robot at each re-evaluation.  The
        wound's edge stays: it is the anatomy around the target, not an obscuration laid over it."""
        return replace(self, haze_alpha=0.0, haze_coverage=0.0, haze_blur_px=0.0, fluid_patches=0, fluid_alpha=0.0,
                       occluder_probability=0.0, motion_blur_px=(0.0, 0.0),
                       description=f"{self.description}; target and lighting only (no sheet, fluid, instrument "
                                   f"or settling blur)")

    @property
    def is_file_target(self) -> bool:
        return ":" not in self.target or Path(self.target).exists()


#: The wound's margin of every built-in dataset: retracted tissue 0.18 m above the target whose edge lies straight
#: above the target's centre line (seen from straight above it hides half the target; each dataset's azimuth
#: puts it on another side).  Chosen from the geometry alone: from the 14-deg-oblique starting directions on
#: the tissue's side the visible strip of target narrows from ~54 mm at 0.6 m to ~32 mm at 0.35 m, from those
#: on the other side it widens to ~150-170 mm.
WOUND_HEIGHT_M = 0.18

#: The built-in conditions, A and B the easiest, E the hardest by their measured *baseline* errors (see the
#: module docstring).  B's gravel photo carries the most texture, so it takes stronger obscuration than A
#: for a similar difficulty; D's fur photo carries the least, so milder conditions already make it harder.
DATASETS: dict[str, Dataset] = {d.name: d for d in (
    Dataset("A", "skimage:ihc", "immunohistochemistry tissue photo, lamp well off axis, moderate glare, "
            "sheet (alpha 0.5) over 15%, settling blur up to 4 px, wound edge on the +x side",
            light_direction=(0.3, 0.2, -1.0), lamp_position_m=(0.45, 0.30, 0.60), glare_strength=0.8,
            glare_radius_m=0.025, glare_spots=(0, 2), gain=(0.8, 1.2),
            haze_alpha=0.5, haze_coverage=0.15, haze_blur_px=1.5, fluid_patches=2, fluid_alpha=0.4,
            occluder_probability=0.15, blur_sigma_px=(0.7, 1.2), motion_blur_px=(0.0, 4.0),
            noise_sigma=(2.0, 5.0), jpeg_quality=(75, 92),
            wound_edge_height_m=WOUND_HEIGHT_M, wound_edge_azimuth_deg=0.0),
    Dataset("B", "skimage:gravel", "gravel photo (bone-like grain, richest texture), lamp nearer the axis, "
            "sheet (alpha 0.65) over 25%, fluid, instrument in 30% of frames, settling blur up to 6 px, "
            "wound edge on the +y side",
            light_direction=(-0.2, 0.3, -1.0), lamp_position_m=(-0.20, 0.15, 0.65),
            glare_strength=1.1, glare_radius_m=0.03, glare_spots=(1, 3), gain=(0.6, 1.35),
            haze_alpha=0.65, haze_coverage=0.25, haze_blur_px=2.0, fluid_patches=3, fluid_alpha=0.5,
            occluder_probability=0.3, blur_sigma_px=(0.9, 1.5), motion_blur_px=(0.0, 6.0),
            noise_sigma=(3.0, 6.5), jpeg_quality=(70, 90),
            wound_edge_height_m=WOUND_HEIGHT_M, wound_edge_azimuth_deg=90.0),
    Dataset("C", "skimage:grass", "grass photo (fibrous, like muscle and tendon), glare, "
            "sheet (alpha 0.48) over 20%, fluid, settling blur up to 4 px, wound edge on the -x side",
            light_direction=(0.0, -0.3, -1.0), lamp_position_m=(0.10, -0.10, 0.70),
            glare_strength=0.85, glare_radius_m=0.025, glare_spots=(0, 3), gain=(0.7, 1.22),
            haze_alpha=0.48, haze_coverage=0.2, haze_blur_px=1.5, fluid_patches=2, fluid_alpha=0.4,
            occluder_probability=0.22, blur_sigma_px=(0.65, 1.2), motion_blur_px=(0.0, 4.0),
            noise_sigma=(2.5, 5.0), jpeg_quality=(75, 92),
            wound_edge_height_m=WOUND_HEIGHT_M, wound_edge_azimuth_deg=180.0),
    Dataset("D", "skimage:chelsea", "fur photo, lamp from the side (strong glare), sheet (alpha 0.5) over 20%, "
            "fluid, instrument in 25% of frames, settling blur up to 4 px, wound edge on the -y side",
            light_direction=(0.4, 0.0, -1.0), lamp_position_m=(0.0, 0.25, 0.60), glare_strength=1.05,
            glare_radius_m=0.03, glare_spots=(1, 3), gain=(0.6, 1.3),
            haze_alpha=0.5, haze_coverage=0.2, haze_blur_px=2.0, fluid_patches=3, fluid_alpha=0.5,
            occluder_probability=0.25, blur_sigma_px=(0.7, 1.1), motion_blur_px=(0.0, 4.0),
            noise_sigma=(2.0, 5.0), jpeg_quality=(70, 89),
            wound_edge_height_m=WOUND_HEIGHT_M, wound_edge_azimuth_deg=270.0),
    Dataset("E", "skimage:ihc", "tissue photo under the lamp (saturating glare on the target), thick sheet "
            "(alpha 0.6) over 35%, fluid, instrument in 40% of frames, settling blur up to 6 px, strong noise, "
            "wound edge on the +x+y side",
            light_direction=(0.0, 0.0, -1.0), lamp_position_m=(0.05, 0.05, 0.65),
            glare_strength=1.3, glare_radius_m=0.035, glare_spots=(2, 4), gain=(0.4, 1.5),
            haze_alpha=0.6, haze_coverage=0.35, haze_blur_px=3.0, fluid_patches=4, fluid_alpha=0.6,
            occluder_probability=0.4, blur_sigma_px=(0.8, 1.2), motion_blur_px=(0.0, 6.0),
            noise_sigma=(3.0, 5.5), jpeg_quality=(65, 88),
            wound_edge_height_m=WOUND_HEIGHT_M, wound_edge_azimuth_deg=45.0),
)}


def resolve_datasets(names: list[str], overrides: Mapping[str, Mapping[str, Any]] | None = None,
                     user_target: str = "") -> list[Dataset]:
    """The named datasets with per-dataset overrides; "U" is dataset A's conditions on ``user_target``."""
    table = dict(DATASETS)
    if user_target:
        path = Path(user_target).expanduser()
        if not path.is_file():
            raise ConfigError(f"params.user_target: image file {path} does not exist; give the path of a "
                              f"photo of the target (PNG/JPEG)")
        table["U"] = DATASETS["A"].with_changes({"name": "U", "target": str(path),
                                                 "description": f"user image {path.name}, dataset A conditions"})
    if not names:
        raise ConfigError("params.datasets: list at least one dataset, e.g. [\"A\"]")
    out = []
    for n in names:
        if n not in table:
            hint = " (set params.user_target to use dataset U)" if n == "U" else nearest(n, list(table))
            raise ConfigError(f"params.datasets: unknown dataset {n!r}{hint}; valid: {', '.join(sorted(table))}")
        out.append(table[n])
    for n, changes in (overrides or {}).items():
        if n not in table:
            raise ConfigError(f"params.dataset_overrides.{n}: no such dataset{nearest(n, list(table))}")
        if not isinstance(changes, Mapping):
            raise ConfigError(f"params.dataset_overrides.{n}: expected a table of field = value")
        out = [d.with_changes(changes) if d.name == n else d for d in out]
    if len({d.name for d in out}) != len(out):
        raise ConfigError(f"params.datasets: a dataset is listed twice: {names}")
    return out
