"""Print the README's stage reference (inputs, outputs, parameters) from the stage declarations,
so the documentation cannot drift from the code: `python scripts/stage_docs.py`.
tests/test_readme.py checks the README holds exactly this text."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.dag import available_stages, load_stage
from pipeline.stage import Input, MeshSource

ORDER = ["prepare_mesh", "sample_cameras", "render_controls", "prompts", "generate_views",
         "delight", "backproject", "build_patches", "train", "pretrain", "make_brush", "complete",
         "fill", "evaluate", "export"]


def _default(field) -> str:
    if field.is_required():
        return "required"
    value = field.get_default()
    return "none" if value is None else f"`{value!r}`".replace("|", "\\|")


def stage_reference(package: str = "stages") -> str:
    names = [n for n in ORDER if n in available_stages(package)]
    names += [n for n in available_stages(package) if n not in ORDER]
    lines = []
    for name in names:
        try:
            st = load_stage(package, name)
        except LookupError:
            continue  # a module of the package that declares no stage
        summary = sys.modules[st.fn.__module__].__doc__ or ""
        lines.append(f"#### `{name}`")
        lines.append("")
        lines.append(summary.strip().split("\n\n")[0].replace("\n", " "))
        lines.append("")
        ins = []
        for k, v in st.inputs.items():
            if isinstance(v, MeshSource):
                ins.append(f"`{k}` (the mesh's file or generate spec)")
            else:
                assert isinstance(v, Input)
                ins.append(f"`{k}` <- `{v.source}`" + (" (optional)" if v.optional else ""))
        lines.append(f"- inputs: {', '.join(ins) or 'none'}")
        outs = ", ".join(f"`{k}` (`{f}`)" for k, f in st.outputs.items())
        lines.append(f"- outputs: {outs}")
        extra = f"; scope {st.scope}" if st.scope != "per_mesh" else ""
        lines.append(f"- resources: {st.resources.cpus} CPU, {st.resources.gpus} GPU{extra}"
                     + ("; warm (keeps its model loaded across meshes)" if st.warm else ""))
        fields = st.params.model_fields
        if fields:
            lines.append("")
            lines.append("| parameter | default | meaning |")
            lines.append("|---|---|---|")
            for fname, field in fields.items():
                doc = (field.description or "").replace("|", "\\|")
                lines.append(f"| `{fname}` | {_default(field)} | {doc} |")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


if __name__ == "__main__":
    print(stage_reference(), end="")
