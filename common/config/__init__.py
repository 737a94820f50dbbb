"""Run configuration: typed dataclasses, the paper's variants, memory estimates."""
