"""The top layer: the root `cropfollow` command, which assembles each package's subcommands,
and the code that uses several packages at once — the benchmarks and the fleet demo.

May import every package; nothing imports it (DESIGN.md, "Layout and layering").
"""
