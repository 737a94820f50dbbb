"""Run configuration: typed dataclasses, the per-environment presets, the paper's variants, the
one resolution of a run (`run.resolve_run`), memory estimates."""
