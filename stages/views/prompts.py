"""Appearance prompts for a subject: a seeded template generator (the default) and an
OpenAI-compatible chat backend that asks an LLM with the paper's prompts (appendix A).

Also the link from a prompt to procedural appearance: `appearance_seed` (a stable per-prompt
seed) and `prompt_hints` (colours, material kind and pattern named in the prompt's words).
"""

from __future__ import annotations

import re
from typing import NamedTuple

import blake3
import numpy as np

from stages.io.images import srgb_to_linear

# The paper's prompts (appendix A). `{subject}` is a short description of the mesh, e.g.
# "sea urchin shell"; `{count}` is how many more prompts the follow-up request asks for.
SYSTEM_PROMPT = (
    "Generate concise, diverse and vivid prompts (~15-25 words) for objects. "
    "Output *one prompt per line*, no numbering."
)
FIRST_USER_PROMPT = (
    "Generate {count} prompts for different kinds of **{subject}** with different appearances in "
    "a studio setting. Use vivid short object centric adjectives instead of long prose"
)
MORE_USER_PROMPT = (
    "Great! Now generate {count} more prompts for **{subject}** with different appearances just "
    "like that."
)

# Colour words (sRGB hex), longest match wins: "smoky purple" before "purple".
COLOURS = {
    "smoky purple": "6e5a7e",
    "rusty orange": "b7521e",
    "slate grey": "6d7b86",
    "ivory": "eee7d2",
    "charcoal": "36393d",
    "cobalt blue": "1f4fa8",
    "emerald green": "1f8a5b",
    "ochre": "c48a2c",
    "crimson": "a8162f",
    "teal": "1b7f80",
    "sand beige": "d2bd93",
    "burnt sienna": "a3502e",
    "olive green": "6b7233",
    "mustard yellow": "d4a52a",
    "coral pink": "e8806f",
    "navy blue": "1f2a55",
    "moss green": "5d7a3a",
    "terracotta": "c1603f",
    "pearl white": "ece8e0",
    "jet black": "1b1b1d",
    "copper": "b26b3c",
    "bronze": "8c6a36",
    "lavender": "a899c9",
    "mint green": "9fd6b5",
    "chocolate brown": "5a3521",
    "honey amber": "d99a36",
    "turquoise": "2fb6a9",
    "brick red": "93372b",
    "sky blue": "7fb3dc",
    "bone white": "e2dac5",
    "plum": "6d2e55",
    "forest green": "2b5235",
    "peach": "f0b48f",
    "steel blue": "4a6e8e",
    "mahogany": "6b2a1e",
    "lemon yellow": "ecd850",
    "ash grey": "a5a59e",
    "salmon": "e28d7a",
    "indigo": "3b2e7a",
    "khaki": "b5a777",
    "red": "b8282a",
    "orange": "e0782a",
    "yellow": "e6c229",
    "green": "3f8f3f",
    "blue": "2f5fb0",
    "purple": "6e3f8f",
    "pink": "e08aa8",
    "brown": "6e4a2f",
    "black": "202022",
    "white": "ededeb",
    "grey": "8a8a88",
    "gray": "8a8a88",
    "gold": "c9a13a",
    "silver": "b9bcc0",
}

# Material words -> material kind of the procedural backend (stages.views.procedural).
MATERIALS = {
    "matte plastic": "matte",
    "fired clay": "matte",
    "rubber": "matte",
    "felt": "matte",
    "chalky plaster": "matte",
    "granite": "stone",
    "marble": "stone",
    "sandstone": "stone",
    "basalt": "stone",
    "porcelain": "glazed",
    "glazed ceramic": "glazed",
    "enamel": "glazed",
    "lacquer": "glazed",
    "reptile skin": "organic",
    "leather": "organic",
    "chitin": "organic",
    "nacre": "organic",
    "brushed steel": "metal",
    "cast iron": "metal",
    "brass": "metal",
    "patinated bronze": "metal",
    "oak wood": "wood",
    "walnut": "wood",
    "driftwood": "wood",
    "bamboo": "wood",
}

# Surface-detail phrases -> pattern of the procedural backend (None: no extra pattern).
DETAILS = {
    "dotted with fine speckles": "spots",
    "covered in rows of tiny bumps": None,
    "marked with faint stripes": "stripes",
    "with mottled patches": None,
    "traced with delicate veins": None,
    "patterned with small scales": "cells",
    "with crackled glaze lines": "cells",
    "banded in soft stripes": "stripes",
    "pitted with tiny holes": "spots",
    "with darker creases": None,
    "freckled with round spots": "spots",
    "with a soft top-to-bottom fade": None,
}
# Pattern words for prompts outside the templates (plural or adjectival forms only, so a subject
# like "spot the cow" does not read as spots).
_PATTERN_WORDS = {
    "spots": "spots",
    "spotted": "spots",
    "speckles": "spots",
    "speckled": "spots",
    "dots": "spots",
    "dotted": "spots",
    "stripes": "stripes",
    "striped": "stripes",
    "bands": "stripes",
    "banded": "stripes",
    "scales": "cells",
    "scaly": "cells",
    "crackled": "cells",
    "tiles": "cells",
    "tiled": "cells",
}

WEAR = (
    "pristine and clean",
    "lightly weathered",
    "dusty in its crevices",
    "worn smooth at the edges",
    "with chipped edges",
    "sun-bleached on top",
    "grime gathered in the creases",
    "faintly scratched",
    "with an aged patina",
    "freshly polished",
)

_TEMPLATES = (
    "A {subject} in {colour} {material}, {detail}, {wear}.",
    "A {colour} and {colour2} {subject} made of {material}, {detail}, {wear}.",
    "{Material} {subject}, {colour} with {colour2} accents, {detail}, {wear}, studio lighting.",
    "Studio shot of a {subject} in {colour} {material}, {detail}, {colour2} in the recesses, "
    "{wear}.",
    "A {subject} of {colour} {material} with {colour2} undertones, {detail}, {wear}.",
)


class PromptHints(NamedTuple):
    """What a prompt names, for the procedural backend.

    colours  : (k, 3) float32 linear RGB of the colour words, in order of appearance (k may be 0)
    material : a material kind of stages.views.procedural, or None
    pattern  : "spots", "stripes", "cells" or None
    """

    colours: np.ndarray
    material: str | None
    pattern: str | None


def template_prompts(subject: str, n: int, rng: np.random.Generator) -> list[str]:
    """`n` distinct templated appearance prompts for `subject` (colour, material, surface detail,
    wear), drawn with `rng`.

    subject : short description of the mesh, e.g. "sea urchin shell"
    n       : number of prompts, 0..20000 (the templates allow millions of combinations)
    returns n distinct strings
    """
    subject = subject.strip()
    if not subject:
        raise ValueError("subject must be a short description of the mesh, got an empty string")
    if not 0 <= n <= 20000:
        raise ValueError(f"n must be in 0..20000, got {n}")
    colours, materials, details = list(COLOURS), list(MATERIALS), list(DETAILS)
    prompts: list[str] = []
    seen: set[str] = set()
    while len(prompts) < n:
        c1, c2 = rng.choice(len(colours), size=2, replace=False)
        material = materials[rng.integers(len(materials))]
        prompt = _TEMPLATES[rng.integers(len(_TEMPLATES))].format(
            subject=subject,
            colour=colours[c1],
            colour2=colours[c2],
            material=material,
            Material=material[0].upper() + material[1:],
            detail=details[rng.integers(len(details))],
            wear=WEAR[rng.integers(len(WEAR))],
        )
        if prompt not in seen:
            seen.add(prompt)
            prompts.append(prompt)
    return prompts


def llm_prompts(
    subject: str,
    n: int,
    *,
    base_url: str,
    model: str,
    api_key: str,
    first_count: int = 10,
    per_request: int = 500,
    max_requests: int = 8,
    timeout_s: float = 120.0,
) -> list[str]:
    """`n` distinct appearance prompts for `subject` from an OpenAI-compatible chat endpoint.

    One conversation, as in the paper: the system prompt and `FIRST_USER_PROMPT` (asking for
    `first_count` prompts), then `MORE_USER_PROMPT` follow-ups asking for
    min(per_request, still missing) more, until `n` distinct prompts arrived or `max_requests`
    were made. Numbering, bullets and quotes the model adds anyway are stripped; duplicates are
    dropped (case-insensitive).

    base_url : endpoint root, e.g. "https://api.openai.com/v1" or "http://127.0.0.1:8000/v1"
    model    : model name the endpoint serves
    api_key  : the secret, passed in by the caller (the engine reads it from the environment);
               it is only handed to the client, never logged, stored or put in an error message
    returns n distinct strings
    """
    try:
        import openai
    except ImportError as exc:
        raise ImportError(
            "the LLM prompt backend needs the openai package: pip install 'gloss-pipeline[llm]'"
        ) from exc
    subject = subject.strip()
    if not subject:
        raise ValueError("subject must be a short description of the mesh, got an empty string")
    if n < 1 or first_count < 1 or per_request < 1 or max_requests < 1:
        raise ValueError(
            f"n, first_count, per_request and max_requests must be >= 1, got {n}, {first_count}, "
            f"{per_request}, {max_requests}"
        )

    client = openai.OpenAI(base_url=base_url, api_key=api_key, timeout=timeout_s)
    messages = [
        {"role": "system", "content": SYSTEM_PROMPT},
        {"role": "user", "content": FIRST_USER_PROMPT.format(count=first_count, subject=subject)},
    ]
    prompts: dict[str, str] = {}
    for _ in range(max_requests):
        try:
            reply = client.chat.completions.create(model=model, messages=messages)
        except openai.APIError as exc:
            message = str(exc).replace(api_key, "***") if api_key else str(exc)
            raise RuntimeError(
                f"prompt endpoint {base_url} (model {model!r}) failed: {type(exc).__name__}: "
                f"{message}; check base_url, model and the API key variable"
            ) from None
        text = (reply.choices[0].message.content or "") if reply.choices else ""
        for line in _prompt_lines(text):
            prompts.setdefault(line.lower(), line)
        if len(prompts) >= n:
            return list(prompts.values())[:n]
        messages.append({"role": "assistant", "content": text})
        count = min(per_request, n - len(prompts))
        messages.append(
            {"role": "user", "content": MORE_USER_PROMPT.format(count=count, subject=subject)}
        )
    raise RuntimeError(
        f"prompt endpoint {base_url} (model {model!r}) gave {len(prompts)} distinct prompts of "
        f"the {n} asked after {max_requests} requests: raise max_requests or lower n"
    )


def appearance_seed(prompt: str, base_seed: int) -> int:
    """A stable seed in [0, 2^63) for the appearance of one prompt: blake3 of the base seed and
    the prompt text, so it is the same in every process and differs between prompts."""
    digest = blake3.blake3(f"{int(base_seed)}\n{prompt}".encode()).digest(length=8)
    return int.from_bytes(digest, "little") >> 1


def prompt_hints(prompt: str) -> PromptHints:
    """Colours, material kind and pattern named in `prompt` (vocabulary of this module, longest
    phrase first, whole words, case-insensitive); works on LLM prompts too."""
    lowered = prompt.lower()
    materials, text = _find_phrases(lowered, MATERIALS)  # first: "patinated bronze" is no colour
    colour_names, _ = _find_phrases(text, COLOURS)
    hexes = [COLOURS[name] for name in colour_names]
    colours = np.array([[int(h[i : i + 2], 16) / 255.0 for i in (0, 2, 4)] for h in hexes])
    material = MATERIALS[materials[0]] if materials else None
    pattern = next((DETAILS[d] for d in DETAILS if d in lowered and DETAILS[d]), None)
    if pattern is None:
        words = set(re.findall(r"[a-z]+", lowered))
        pattern = next((p for w, p in _PATTERN_WORDS.items() if w in words), None)
    return PromptHints(
        colours=srgb_to_linear(colours.reshape(-1, 3)).astype(np.float32),
        material=material,
        pattern=pattern,
    )


def _find_phrases(text: str, vocabulary: dict) -> tuple[list[str], str]:
    """Phrases of `vocabulary` found in `text` as whole words, longest first and without overlap,
    in order of appearance; and `text` with them blanked out."""
    found: list[tuple[int, str]] = []
    for name in sorted(vocabulary, key=len, reverse=True):
        for match in re.finditer(rf"\b{re.escape(name)}\b", text):
            found.append((match.start(), name))
        text = re.sub(rf"\b{re.escape(name)}\b", " " * len(name), text)
    return [name for _, name in sorted(found)], text


def _prompt_lines(text: str) -> list[str]:
    """Non-empty prompt lines of a reply, without numbering, bullets, quotes or header lines."""
    lines = []
    for raw in text.splitlines():
        line = re.sub(r"^\s*(?:\d+\s*[.)]|[-*\u2022])\s*", "", raw).strip().strip("\"'`").strip()
        if line and not line.endswith(":"):
            lines.append(" ".join(line.split()))
    return lines
