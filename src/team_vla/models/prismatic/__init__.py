"""What the two Prismatic families share: OpenVLA-OFT (``models/openvla_oft/``) and the
original OpenVLA (``models/openvla/``) both read a Prismatic checkpoint (``config``,
``checkpoint``), run the fused DINOv2 + SigLIP towers (``vision``), the projector
(``projector``) and the Llama-2 backbone on the compressor loop (``backbone``), prepare
frames and prompts alike (``image``, ``processor``, ``preprocessor_config``, ``sequence``),
un-normalise with the same statistics (``stats``), and carry the same properties and
processor (``model``); ``recipe`` makes their random and golden weights. Each family's own
folder holds only what differs (OFT: its sequence with proprio and the L1 head; OpenVLA:
its causal prefill, decoding and action tokens).
"""
