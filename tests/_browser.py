"""The headless Debian Chromium the browser tests drive through Playwright."""

from __future__ import annotations

import os
import shutil

#: the browser binary (``ARL_CHROMIUM`` overrides; ``scripts/install.sh`` installs it)
CHROMIUM = os.environ.get("ARL_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
#: its flags: headless, no sandbox (root in CI), no GPU, no background traffic
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
    "--autoplay-policy=no-user-gesture-required",
]
