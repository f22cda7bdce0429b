"""Python face of the embeddable C++ runtime: Rectifier, direction vectors."""
