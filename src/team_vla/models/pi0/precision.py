"""openpi's precision policy: which tensors stay float32 in a bfloat16 pi0.

Its own module because both the model (casting itself) and the checkpoint loader (casting
what it reads) apply it, and the model imports the loader.
"""

from __future__ import annotations

#: name fragments of tensors openpi keeps float32 in a bfloat16 model (golden
#: ``names_shapes_full.json``): SigLIP's patch and position embeddings, every Gemma norm
#: (adaRMS ``dense`` included) and the projections outside PaliGemma.
_FLOAT32_FRAGMENTS = (
    "vision_tower.vision_model.embeddings.patch_embedding.",
    "vision_tower.vision_model.embeddings.position_embedding.",
    "input_layernorm",
    "post_attention_layernorm",
    "model.norm",
)


def keeps_float32(name: str) -> bool:
    """True for a tensor openpi keeps float32 whatever the model dtype."""
    return not name.startswith("paligemma_with_expert.") or any(f in name for f in _FLOAT32_FRAGMENTS)
