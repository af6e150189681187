"""Compile the fake Kinova command layer (and the comm layer it dlopens) for a test session."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

SOURCE_DIR = Path(__file__).resolve().parent

#: family → (file name, extra compiler flags, comm layer the library dlopens by bare name)
_FAMILIES = {
    "usb": ("USBCommandLayerUbuntu.so", [], "USBCommLayerUbuntu.so"),
    "ethernet": ("EthCommandLayerUbuntu.so",
                 ["-DFAKE_ETHERNET", "-DKINOVA_PREFIX=Ethernet_", '-DCOMM_LAYER="EthCommLayerUbuntu.so"'],
                 "EthCommLayerUbuntu.so"),
}


def build_fake_library(directory: Path, family: str = "usb", *, with_comm_layer: bool = True) -> Path:
    """Build the fake command layer of ``family`` into ``directory`` (plus its comm layer); return its path.

    Skips the calling test when no C compiler is available.
    """
    compiler = shutil.which("gcc") or shutil.which("cc")
    if compiler is None:
        pytest.skip("no C compiler (gcc/cc) to build the fake Kinova library")
    name, flags, comm = _FAMILIES[family]
    directory.mkdir(parents=True, exist_ok=True)
    library = directory / name
    common = [compiler, "-shared", "-fPIC", "-O1", "-std=c11", "-D_POSIX_C_SOURCE=200809L", "-Wall", "-Wextra", "-Werror"]
    subprocess.run(common + flags + ["-o", str(library), str(SOURCE_DIR / "fake_kinova.c"), "-ldl", "-lm"],
                   check=True, capture_output=True, timeout=120)
    if with_comm_layer:
        subprocess.run(common + ["-o", str(directory / comm), str(SOURCE_DIR / "fake_comm_layer.c")],
                       check=True, capture_output=True, timeout=120)
    return library


@pytest.fixture(scope="module")
def usb_path(tmp_path_factory) -> Path:
    """The fake USB command layer, with its comm layer next to it."""
    return build_fake_library(tmp_path_factory.mktemp("kinova_usb"), "usb")


@pytest.fixture(scope="module")
def eth_path(tmp_path_factory) -> Path:
    """The fake Ethernet command layer (``Ethernet_`` symbols), with its comm layer next to it."""
    return build_fake_library(tmp_path_factory.mktemp("kinova_eth"), "ethernet")
