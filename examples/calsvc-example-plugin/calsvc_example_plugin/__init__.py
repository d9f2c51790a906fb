"""Example third-party calsvc plugins (see docs/plugin-authors.md)."""

from calsvc_example_plugin.ascii_arm import AsciiArm, AsciiArmConfig, AsciiArmEmulator
from calsvc_example_plugin.replay import ReplayConfig, ReplayInstrument

__all__ = ["AsciiArm", "AsciiArmConfig", "AsciiArmEmulator", "ReplayConfig", "ReplayInstrument"]
