"""The registry of methods. A method is one config tree (a dataclass of sections; presets and
ablations are dotted overrides of it) plus how to read its data, what to store about that data
in the run (its data record), and how to build its task. Commands are generic over this registry
(docs/design.md, "Adding a method")."""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import torch

from ngpkit.errors import NgpError
from ngpkit.tasks.data_records import check_image_record, check_radiance_record, check_sdf_record

Family = Literal["radiance", "image", "sdf"]


@dataclass(frozen=True)
class Method:
    name: str
    summary: str
    family: Family  # radiance methods can be rendered, evaluated on views, exported and viewed
    config_cls: type
    presets: dict[str, dict]
    ablations: dict[str, dict]
    load_data: Callable[[Any], Any]  # config -> the training data (Scene, image, mesh)
    # (config, data) -> the data record: JSON the run keeps (RUN/frame.json) to reopen without recomputing
    data_record: Callable[[Any, Any], dict]
    # (config, data or None, data record, device, comm) -> task; comm: the data-parallel workers
    # (ngpkit.distributed.Comm; None: one process), for the methods that train under --nproc
    build: Callable[[Any, Any, dict, torch.device, Any], Any]
    # dotted config fields -> the value runs saved before that field existed were trained with
    saved_run_defaults: dict[str, Any] = field(default_factory=dict)
    # the data record as read back -> NgpError naming a missing or malformed field (ngpkit.tasks.data_records)
    check_data_record: Callable[[dict], None] = lambda record: None
    # (saved config tree, the kind of its scene or None) -> the tree in today's layout, for
    # methods whose sections were reorganised (the module's `upgrade_saved_layout`)
    upgrade_layout: Callable[[dict, str | None], dict] | None = None
    # (config, data) -> the config with what the data decides settled, before the run saves it
    settle: Callable[[Any, Any], Any] = lambda config, data: config

    def default_config(self) -> Any:
        return self.config_cls()

    def upgrade_saved_config(self, values: dict, scene_kind: str | None = None) -> dict:
        """A run's saved config in today's layout (`upgrade_layout`) with the fields it predates
        set as it was trained (`saved_run_defaults`); `scene_kind`: its scene's, where known."""
        values = copy.deepcopy(values)
        if self.upgrade_layout is not None and isinstance(values, dict):
            values = self.upgrade_layout(values, scene_kind)
        for dotted, value in self.saved_run_defaults.items():
            *sections, name = dotted.split(".")
            node = values
            for section in sections:
                node = node.setdefault(section, {}) if isinstance(node, dict) else None
            if isinstance(node, dict):  # anything else is left as it is, for from_dict to name
                node.setdefault(name, value)
        return values


# --- radiance fields --------------------------------------------------------------------------


def load_radiance_scene(config) -> Any:
    """The scene named by a radiance config's data section (kind / background overrides applied)."""
    from ngpkit.data import load_scene
    from ngpkit.data.splits import limit_train_views

    d = config.data
    if not d.path:
        raise NgpError("no dataset given")
    from ngpkit.data.image_store import image_storage

    with image_storage(d.cache_dir, d.in_memory):  # where the decoded images go (RAM or the cache)
        scene = load_scene(d.path, downscale=d.downscale, strict=d.strict,
                           kind=None if d.scene_kind == "auto" else d.scene_kind,
                           background=None if d.background == "auto" else d.background,
                           allow_outside_paths=d.allow_outside_paths)
    return limit_train_views(scene, d.train_views)


def _radiance(name: str, summary: str, module: str, config_cls: str, task_cls: str,
              normalization: Callable[[Any, Any], Any]) -> Callable[[], Method]:
    def factory() -> Method:
        import importlib

        mod = importlib.import_module(module)

        def data_record(config, scene) -> dict:
            return {"normalization": normalization(scene, config).to_dict()}

        def build(config, scene, record: dict, device: torch.device, comm=None):
            from ngpkit.cameras import Normalization
            from ngpkit.data.normalize import apply_normalization

            if scene is None:
                raise NgpError(f"method '{name}' needs its scene to build")
            scene = apply_normalization(scene, Normalization.from_dict(record["normalization"]))
            return getattr(mod, task_cls)(scene, config, device, comm)

        return Method(name, summary, "radiance", getattr(mod, config_cls), mod.PRESETS,
                      getattr(mod, "ABLATIONS", {}), load_radiance_scene, data_record, build,
                      getattr(mod, "SAVED_RUN_DEFAULTS", {}), check_radiance_record,
                      getattr(mod, "upgrade_saved_layout", None), getattr(mod, "settle_config", lambda c, d: c))

    return factory


def _nerf_normalization(scene, config=None):
    from ngpkit.cameras import Normalization
    from ngpkit.data.normalize import forward_facing_normalization

    return forward_facing_normalization(scene) if scene.forward_facing else Normalization()


def _ngp_normalization(scene, config=None):
    """Instant-NGP's unit cube; NeRF's recentred forward-facing frame for scenes marched in NDC."""
    from ngpkit.data.normalize import forward_facing_normalization, unit_cube_normalization
    from ngpkit.tasks.ngp import uses_ndc

    ndc = uses_ndc(scene, False if config is None else config.rays.ndc)
    return forward_facing_normalization(scene) if ndc else unit_cube_normalization(scene)


# --- image and SDF fitting --------------------------------------------------------------------


def _image() -> Method:
    from ngpkit.tasks.image import ImageConfig, ImageTask, load_image, source_info

    def load(config):
        return load_image(config.data)  # in memory, or streamed from a tiled cache when large

    def build(config, image, record: dict, device: torch.device, comm=None):  # one process
        return ImageTask(config, image, device, source=record.get("source"))

    return Method("image", "fit an image with a 2D hash grid (Instant-NGP §5.1)", "image", ImageConfig, {}, {},
                  load, lambda config, image: {"source": source_info(image)}, build, check_data_record=check_image_record)


def _sdf() -> Method:
    from ngpkit.meshes.sdf import MeshNormalization, MeshSDF
    from ngpkit.tasks.sdf import SdfConfig, SdfTask

    def load(config):
        if not config.data.path:
            raise NgpError("no mesh given")
        return MeshSDF.from_file(config.data.path, config.data.margin, config.data.sign)

    def data_record(config, data) -> dict:
        gt, norm = data
        return {"normalization": dataclasses.asdict(norm), "mesh_closed": gt.closed}

    def build(config, data, record: dict, device: torch.device, comm=None):  # one process
        n = record["normalization"]
        norm = MeshNormalization(center=tuple(n["center"]), scale=float(n["scale"]))
        return SdfTask(config, None if data is None else data[0], norm, device)

    return Method("sdf", "fit a mesh's signed distance with a 3D hash grid (Instant-NGP §5.2)", "sdf", SdfConfig,
                  {}, {}, load, data_record, build, check_data_record=check_sdf_record)


_FACTORIES: dict[str, Callable[[], Method]] = {
    "ngp": _radiance("ngp", "Instant-NGP radiance field (hash grid; occupancy grid for objects, proposal networks for real captures)", "ngpkit.tasks.ngp",
                     "NgpConfig", "NgpTask", _ngp_normalization),
    "nerf": _radiance("nerf", "NeRF as in Mildenhall et al. 2020 (frequency encoding, coarse + fine)",
                      "ngpkit.tasks.nerf", "NerfConfig", "NerfTask", _nerf_normalization),
    "image": _image,
    "sdf": _sdf,
}
METHOD_NAMES = tuple(_FACTORIES)


def get_method(name: str) -> Method:
    if not isinstance(name, str) or name not in _FACTORIES:
        raise NgpError(f"unknown method '{name}' (choose from {', '.join(METHOD_NAMES)})")
    return _FACTORIES[name]()


def build_config(method: Method, preset: str | None = None, ablations: list[str] | None = None,
                 overrides: dict | None = None, base: Any = None) -> Any:
    """The method's config tree: `base` (default: the defaults) with the preset, then each
    ablation, then the overrides applied (all dotted-key dicts, type-checked)."""
    from ngpkit.tasks.config import apply_overrides

    config = method.default_config() if base is None else base
    if preset is not None:
        if preset not in method.presets:
            have = ", ".join(method.presets) or "none"
            raise NgpError(f"method '{method.name}' has no preset '{preset}' (have: {have})")
        config = apply_overrides(config, method.presets[preset], f"preset {preset}:")
    for name in ablations or []:
        if name not in method.ablations:
            have = ", ".join(method.ablations) or "none"
            raise NgpError(f"method '{method.name}' has no ablation '{name}' (have: {have})")
        config = apply_overrides(config, method.ablations[name], f"ablation {name}:")
    if overrides:
        config = apply_overrides(config, overrides)
    return config
