"""Shared by the console tests and the screenshot script: a daemon on emulators, the console, Chromium."""

from __future__ import annotations

import os
import shutil
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from calsvc.config import parse_config
from calsvc.daemon import Daemon
from tests.test_daemon import emulator_cell, free_endpoint

USERS = {"olga": ("operator", "operator-pw-1"), "victor": ("viewer", "viewer-pw-1")}
CHROME_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--disable-dev-shm-usage", "--window-size=1280,1000"]


def write_users(path: Path) -> Path:
    from calsvc.console.users import add_user

    for name, (role, password) in USERS.items():
        add_user(path, name, role, password)
    return path


@dataclass
class Moves:
    """Every joint move the emulated robot's world starts, and every stop, with monotonic times."""

    moves: list[float] = field(default_factory=list)
    stops: list[float] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def attach(self, world: Any) -> None:
        move, stop = world.move_joints, world.stop

        def moving(q: Any) -> float:
            with self.lock:
                self.moves.append(time.monotonic())
            return float(move(q))

        def stopping() -> None:
            with self.lock:
                self.stops.append(time.monotonic())
            stop()

        world.move_joints, world.stop = moving, stopping


@dataclass
class Site:
    daemon: Daemon
    endpoint: str
    url: str
    users: Path
    moves: Moves
    state_dir: Path


@contextmanager
def site(tmp: Path, faults: str | None = None) -> Iterator[Site]:
    """A daemon with cell ``motta`` on the ABB S3 and ROMER emulators, and the console in a thread.

    ``faults``: a calsvc.faults spec injected into the devices (docs/reliability.md)."""
    from calsvc.console.server import Server, ZenohOptions, bind, make_console

    endpoint = free_endpoint()
    state = tmp / "state"
    config = parse_config({"service": {"state_dir": str(state), "zenoh": {"listen": [endpoint]}},
                           "cells": {"motta": emulator_cell()}})
    if faults is None:
        daemon = Daemon(config).start()
    else:
        from calsvc.faults import FaultRegistry, parse

        daemon = Daemon(config, FaultRegistry(parse(faults))).start()
    moves = Moves()
    world = daemon.cells["motta"].world
    assert world is not None
    moves.attach(world)
    server = None
    try:
        users = write_users(tmp / "users.txt")
        console = make_console(users, ZenohOptions(connect=endpoint), tmp / "cache")
        server = Server(console, bind("127.0.0.1:0")).start()
        yield Site(daemon, endpoint, server.url, users, moves, state)
    finally:
        if server is not None:
            server.stop()
        daemon.stop()


def chromium_paths() -> tuple[str, str]:
    browser = next((p for p in (shutil.which(n) for n in ("chromium", "chromium-browser")) if p), None)
    driver = shutil.which("chromedriver")
    if browser and driver:
        return browser, driver
    reason = "headless Chromium and its driver are not installed (Debian: apt-get install -y chromium chromium-driver)"
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(reason)
    pytest.skip(reason)


def start_browser(profile: Path) -> Any:
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ModuleNotFoundError:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("selenium is not installed (pip install -e '.[console]')")
        pytest.skip("selenium is not installed (pip install -e '.[console]')")
    browser, driver = chromium_paths()
    options = webdriver.ChromeOptions()
    options.binary_location = browser
    for flag in CHROME_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={profile}")
    options.set_capability("goog:loggingPrefs", {"performance": "ALL"})
    return webdriver.Chrome(options=options, service=Service(driver))


def sign_in(driver: Any, url: str, name: str) -> None:
    from selenium.webdriver.common.by import By

    driver.get(url + "/login")
    driver.find_element(By.ID, "user").send_keys(name)
    driver.find_element(By.ID, "password").send_keys(USERS[name][1])
    driver.find_element(By.ID, "signin").click()
