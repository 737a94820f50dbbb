"""The application layer: the `bher` command, `bher run`, the one-process runner, grids, plots,
the router. The only part of bher.common that may import the role packages."""
