"""Built-in machine descriptions shipped with the package (usable by name, e.g. ``mcu5x``)."""
