"""Stage params from the catalog, a run config and ``--set``: one builder, one validator.

A stage's params are a frozen dataclass; a field whose default is itself a dataclass is a
nested group (``forest.model`` is a :class:`ForestParams`), set with a nested mapping
(``params: {forest: {model: {n_trees: 100}}}``) or a dotted path
(``--set forest.model.n_trees=100``). Unknown names fail with the full dotted path and the
names that exist; a value the dataclass refuses fails with its own message under that path.

The catalog's gripper fills every field named ``gripper``; a params class may also take
defaults from the gripper with a ``gripper_defaults(spec) -> dict`` classmethod (values the
user did not set).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping

__all__ = ["build_params", "merge", "dotted", "gripper_spec"]


def gripper_spec(mapping: Mapping[str, Any] | None):
    """The catalog's gripper (or the default Franka Panda hand)."""
    from graspforge.stages.common.gripper import FRANKA_PANDA, GripperSpec

    return FRANKA_PANDA if mapping is None else GripperSpec.from_mapping(dict(mapping))


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return dataclasses.MISSING


def _group_class(cls: type, name: str) -> type | None:
    """The dataclass a field holds, from its annotation (``X``, ``X | None``), if any."""
    import typing

    try:
        hint = typing.get_type_hints(cls).get(name)
    except Exception:  # noqa: BLE001 (an unresolvable annotation: not a group)
        return None
    for h in (hint, *typing.get_args(hint)):
        if isinstance(h, type) and dataclasses.is_dataclass(h):
            return h
    return None


def build_params(cls: type, overrides: Mapping[str, Any] | None, where: str,
                 gripper: Mapping[str, Any] | None = None, base: Any = None):
    """A validated ``cls`` from ``overrides`` (nested mappings for nested groups).

    Parameters
    ----------
    cls : type
        Frozen dataclass of the params.
    overrides : mapping
        Field name -> value; a nested group takes a mapping of its own fields.
    where : str
        Dotted name for messages (``"forest"``, ``"forest.model"``).
    gripper : mapping, optional
        The catalog's gripper spec (fills ``gripper`` fields and ``gripper_defaults``).
    base : cls instance, optional
        Start from this value instead of the defaults (nested groups start from their default).
    """
    overrides = dict(overrides or {})
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        hints = [f"{u} is {g}.{u}" for u in unknown for g, f in fields.items()
                 if dataclasses.is_dataclass(_default(f)) and u in {x.name for x in dataclasses.fields(_default(f))}]
        raise ValueError(f"params.{where}: unknown parameter(s) {', '.join(unknown)}; "
                         f"known: {', '.join(sorted(fields)) or 'none'}"
                         + (f" (nested: {'; '.join(hints)})" if hints else ""))
    kwargs: dict[str, Any] = {}
    for name, value in overrides.items():
        if name == "gripper":
            continue
        start = getattr(base, name) if base is not None else _default(fields[name])
        if isinstance(value, Mapping) and dataclasses.is_dataclass(start):
            kwargs[name] = build_params(type(start), value, f"{where}.{name}", gripper, base=start)
        elif isinstance(value, Mapping) and (group := _group_class(cls, name)) is not None:
            # a group whose default is None (derived later): built from the group's defaults
            kwargs[name] = build_params(group, value, f"{where}.{name}", gripper)
        else:
            kwargs[name] = value
    if "gripper" in fields:
        if gripper is not None:
            kwargs["gripper"] = gripper_spec(gripper)
        elif isinstance(overrides.get("gripper"), Mapping):
            kwargs["gripper"] = gripper_spec(overrides["gripper"])
        elif "gripper" in overrides:
            kwargs["gripper"] = overrides["gripper"]
    hook = getattr(cls, "gripper_defaults", None)
    if hook is not None and gripper is not None:
        for k, v in hook(gripper_spec(gripper)).items():
            kwargs.setdefault(k, v)
    try:
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"params.{where}: {exc}") from None


def merge(*layers: Mapping[str, Any] | None) -> dict[str, Any]:
    """Deep merge of nested mappings, later layers winning (catalog, then config, then --set)."""
    out: dict[str, Any] = {}
    for layer in layers:
        for k, v in (layer or {}).items():
            if isinstance(v, Mapping) and isinstance(out.get(k), dict):
                out[k] = merge(out[k], v)
            elif isinstance(v, Mapping):
                out[k] = merge(v)
            else:
                out[k] = v
    return out


def dotted(path: str, value: Any) -> dict[str, Any]:
    """``"forest.model.n_trees", 100`` -> ``{"forest": {"model": {"n_trees": 100}}}``."""
    parts = path.split(".")
    if len(parts) < 2 or not all(parts):
        raise ValueError(f"a parameter path is STAGE.PARAM[.FIELD...], got {path!r}")
    out: dict[str, Any] = {parts[-1]: value}
    for p in reversed(parts[:-1]):
        out = {p: out}
    return out
