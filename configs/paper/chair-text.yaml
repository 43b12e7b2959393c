# Conditional generation (paper section 5.3) on chairs: both stages conditioned on the
# 768-d OpenAI CLIP ViT-L/14 text embedding of each shape (a Text2Shape caption),
# read from clip_text.npy in the prepared shape folder (pointuv/data/shape.py). The authors'
# conditional networks: the coarse net takes CLIP through Linear(768, 256)-SiLU-Linear(256, 64)
# instead of a style label (28,010,054 parameters), the fine U-Net adds it to its time
# embedding through Linear(768, 128)-SiLU-Linear(128, 128) (53,369,379 parameters).
base: chair.yaml
name: paper-chair-text
coarse:
  style_guidance: false
  cond_dim: 768
  cond_hidden: 256
fine:
  cond_dim: 768
