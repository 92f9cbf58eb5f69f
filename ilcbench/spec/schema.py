"""The spec described from its pydantic models: a JSON Schema of the whole spec (editors
complete and check specs with it: the YAML language server's
``# yaml-language-server: $schema=ilcbench.schema.json``) and the fields of one component,
for ``ilcbench list law q_filtered``.

A section with a ``kind`` (plant, reference, law, feedback) is a ``oneOf`` over every
registered kind, each with ``kind`` fixed: the schema knows that ``lookahead`` belongs to
``q_filtered`` and ``weights`` to ``norm_optimal``.
"""

from __future__ import annotations

import typing

SCHEMA_ID = "https://ilcbench.invalid/spec.schema.json"


def json_schema() -> dict:
    """The JSON Schema (draft 2020-12) of a spec, every registered kind included."""
    from pydantic.json_schema import models_json_schema

    from .load import SECTIONS
    from .model import Spec

    models = [(Spec, "validation")]
    kinds = {}
    for section, registry in SECTIONS.items():
        for name, cls in registry.items():
            models.append((cls.Spec, "validation"))
            kinds.setdefault(section, []).append((name, cls.Spec))
    refs, schema = models_json_schema(models, ref_template="#/$defs/{model}")
    defs = schema["$defs"]
    top = dict(defs[refs[(Spec, "validation")]["$ref"].split("/")[-1]])
    top["properties"] = dict(top["properties"])
    for section, entries in kinds.items():
        options = []
        for name, model in entries:
            ref = refs[(model, "validation")]["$ref"]
            options.append({"allOf": [{"$ref": ref}],
                            "properties": {"kind": {"const": name}}, "required": ["kind"]})
        entry = {"oneOf": options, "description": top["properties"][section].get(
            "description", f"the {section}: one of the registered kinds")}
        if section == "feedback":          # optional, default none
            entry["default"] = {"kind": "none"}
        top["properties"][section] = entry
    top.pop("title", None)
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": SCHEMA_ID,
            "title": "ilcbench experiment spec", **top, "$defs": defs}


def fields(model, prefix: str = "") -> list[dict]:
    """Every field of a section model, nested sections flattened with dotted names: name,
    type (as the JSON Schema says it), default, description (the pydantic model's own)."""
    from pydantic import BaseModel

    props = model.model_json_schema()["properties"]
    rows = []
    for name, info in model.model_fields.items():
        if name == "kind":
            continue
        dotted = f"{prefix}{name}"
        default = "(required)" if info.is_required() else (
            "(computed)" if info.default_factory is not None else info.default)
        rows.append({"field": dotted, "type": _type_text(props.get(name, {})),
                     "default": default, "description": info.description or ""})
        nested = _model_of(info.annotation)
        if nested is not None and issubclass(nested, BaseModel):
            rows += fields(nested, dotted + ".")
    return rows


def _type_text(prop: dict) -> str:
    """A JSON Schema property as a short type: number | list[number] | 'a'|'b' | Name
    (``true``, JSON Schema's "anything", as ``any``: a mapping of any values)."""
    if not isinstance(prop, dict):
        return "any"
    if "enum" in prop:
        return "|".join(str(v) for v in prop["enum"])
    if "const" in prop:
        return repr(prop["const"])
    if "$ref" in prop:
        return prop["$ref"].split("/")[-1]
    if "anyOf" in prop:
        return " | ".join(_type_text(p) for p in prop["anyOf"])
    kind = prop.get("type")
    if kind == "array":
        return f"list[{_type_text(prop.get('items', {}))}]"
    if kind == "object":
        return f"{{str: {_type_text(prop.get('additionalProperties', {}))}}}"
    return {"number": "number", "integer": "integer", "string": "text", "boolean": "bool",
            "null": "null"}.get(kind, "any")


def _model_of(annotation):
    from pydantic import BaseModel

    for arg in (annotation, *typing.get_args(annotation)):
        if isinstance(arg, type) and issubclass(arg, BaseModel):
            return arg
    return None


__all__ = ["SCHEMA_ID", "fields", "json_schema"]
