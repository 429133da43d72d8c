"""One builder for the kernels' parameter structs: a ``wp.struct`` filled from a config's fields.

A struct field takes the value given by name, else the config's attribute of the same name, so a
field that is a plain copy of a config field is written twice (config, struct), not three times;
the builder refuses a struct left with a field unset or a value for a field the struct lacks."""

from __future__ import annotations


def struct_from(struct_type, config=None, **values):
    """A ``struct_type`` instance with every field set from ``values`` or, by name, from ``config``.

    ValueError naming the struct and the fields when one is neither given nor on ``config``, or when
    ``values`` names a field the struct does not have."""
    fields = list(struct_type.vars)
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ValueError(f"{struct_type.key}: no field {', '.join(unknown)} (fields: {', '.join(fields)})")
    missing = [f for f in fields if f not in values and not hasattr(config, f)]
    if missing:
        source = type(config).__name__ if config is not None else "no config"
        raise ValueError(f"{struct_type.key}: {', '.join(missing)} neither given nor a field of {source}")
    out = struct_type()
    for name in fields:
        setattr(out, name, values[name] if name in values else getattr(config, name))
    return out
