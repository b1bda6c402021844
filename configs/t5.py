r"""T5 from high-level PDDL or low-level actions to summaries or instructions (Table 1 rows 1-2, 5-6).

    python -m alfsum_jax.main --workdir runs/pddl_sum \
      --config configs/t5.py:input=pddl,target=summary,size=base \
      --config.init_from=/path/to/t5-base --config.data.data_dir=data/alfred

``size``: a named T5 size (``alfsum_jax.models.t5.SIZES``: tiny, cpu_small,
small, base, large, xl); with ``init_from`` (a Hugging Face T5 directory or hub
id such as ``t5-base``) the default is the checkpoint's own shape and its
tokenizer (``hf:<init_from>``) unless ``tokenizer=`` says otherwise. ``smoke``:
seconds on CPU.
"""

from alfsum_jax import config_lib

# Sizes for accelerators: bf16 compute over f32 parameters and optimizer state, scanned layers
# (one layer compiled), parameters and optimizer state sharded over every device (FSDP: compiled
# for v5e-8, the step reads 2.9x fewer HBM bytes than data parallel for t5-base, 2.7x for
# t5-large). Each fits a v5e-8 at the default global batch of 32 without rematerialisation
# (flan-t5-xl: 8.8 of 16 GiB); add --config.model.t5.remat=True for larger batches.
# docs/SCALING.md has the compiled memory and the roofline of each choice.
ACCELERATOR_SIZES = {
  size: (dict(dtype="bfloat16", scan_layers=True), dict(data=-1, fsdp=-1))
  for size in ("base", "large", "xl")
}


def get_config(arg=None):
  a = config_lib.parse_arg(
    arg,
    input="pddl",
    target="summary",
    size="",
    smoke=False,
    init_from="",
    tokenizer="",
    data_dir="data/alfred",
  )
  c = config_lib.base_config()
  c.model.name = "t5"
  c.model.t5.size = a.size or ("pretrained" if a.init_from else "small")
  if a.size in ACCELERATOR_SIZES:
    t5_fields, mesh_fields = ACCELERATOR_SIZES[a.size]
    c.model.t5.update(t5_fields)
    c.mesh.update(mesh_fields)
  c.init_from = a.init_from
  c.data.data_dir = a.data_dir
  c.data.source_view = config_lib.view(a.input)
  c.data.target_view = config_lib.view(a.target)
  tokenizer = a.tokenizer or (f"hf:{a.init_from}" if a.init_from else "spm")
  c.data.source_tokenizer = c.data.target_tokenizer = tokenizer
  long_input = c.data.source_view == "actions"
  instructions = c.data.target_view == "instructions"
  c.data.source_buckets = (128, 256, 512, 768) if long_input else (32, 64, 128)
  c.data.target_buckets = (64, 128, 192) if instructions else (16, 32, 48)
  c.data.length_grouping = 16  # batches of similar lengths (docs/PERFORMANCE.md)
  if a.init_from:  # fine-tuning a pretrained t5-base as the paper does
    c.optimizer.update(dict(name="adamw", learning_rate=3e-4, warmup_steps=100, weight_decay=0.0))
  if a.smoke:
    config_lib.apply_smoke(c)
  return c
