"""The console in a real browser: Debian's headless Chromium, driven by Playwright, against a real
learner on 127.0.0.1 whose web port speaks the Connect protocol through the gRPC server's own
handlers, with a read and a write token.

One session, as a person would: a write without a token, then with the read token, is refused
in the page with the API's words; a bad field shows the API's message; the form starts a small
run (one hyperparameter changed from its preset); the run's page gains curve points from
WatchRun; Stop ends it in STOPPED. ``A2PR_CONSOLE_SCREENSHOT=docs/console.png`` also writes the
run page's picture that docs/service.md shows.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.security.auth import TokenInterceptor, Tokens
from services.security.decoding import StrictDecodingInterceptor

READ_TOKEN = "read-token-0123456789abcdef"
WRITE_TOKEN = "write-token-0123456789abcdef"

#: The launch flags of the project's browser tests: no network of Chromium's own, no first-run UI.
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def _chromium() -> str:
    path = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
    if path:
        return path
    msg = "chromium not on PATH (Debian: bash deploy/ci/install-tools.sh)"
    if os.environ.get("CI"):
        pytest.fail(msg)
    pytest.skip(msg)


@pytest.fixture
def console(tmp_path: Path, data_dir: Path) -> Iterator[str]:
    from services.learner.server import serve

    interceptors = [TokenInterceptor(Tokens(READ_TOKEN, WRITE_TOKEN)), StrictDecodingInterceptor()]
    server = serve(
        port=0, root_dir=tmp_path / "root", metrics_port=None, data_dir=data_dir, web_port=0, interceptors=interceptors
    )
    try:
        assert server.web_url is not None
        yield server.web_url
    finally:
        server.stop()


@pytest.fixture
def page(tmp_path: Path) -> Iterator[object]:
    executable = _chromium()
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(tmp_path / "chromium-profile"),  # a fresh --user-data-dir
            executable_path=executable,
            headless=True,
            args=CHROMIUM_FLAGS,
            viewport={"width": 1280, "height": 1000},
        )
        try:
            yield context.new_page()
        finally:
            context.close()


def _fill(page, name: str, value: str) -> None:
    page.fill(f"#start-form [name={name}]", value)


def _start(page) -> None:
    page.click("#start")


def _error_text(page, selector: str, timeout_s: float = 30.0) -> str:
    page.wait_for_function(
        f"() => document.querySelector('{selector}').textContent.length > 0", timeout=timeout_s * 1000
    )
    return page.text_content(selector) or ""


def _set_token(page, token: str) -> None:
    page.fill("#token", token)
    page.dispatch_event("#token", "change")


def test_a_browser_starts_watches_and_stops_a_run(console: str, page) -> None:
    page.goto(console)
    page.wait_for_selector("body[data-ready='1']", timeout=30_000)

    # Without a token: the table and a write are refused, in the API's words.
    assert _error_text(page, "#runs-error").startswith("unauthenticated: missing bearer token")
    _fill(page, "task", "hopper-random")
    _start(page)
    assert _error_text(page, "#start-error").startswith("unauthenticated: missing bearer token")

    # The read token reads, but does not write.
    _set_token(page, READ_TOKEN)
    page.wait_for_function("() => document.querySelector('#runs-error').textContent === ''", timeout=30_000)
    _fill(page, "task", "hopper-random")
    _start(page)
    page.wait_for_function(
        "() => document.querySelector('#start-error').textContent.startsWith('permission_denied')", timeout=30_000
    )
    assert page.text_content("#start-error") == "permission_denied: StartTraining needs the write token"

    # A bad field: the API's message, field first.
    _set_token(page, WRITE_TOKEN)
    _fill(page, "task", "hopper-random")
    _fill(page, "steps", "0")
    _start(page)
    page.wait_for_function(
        "() => document.querySelector('#start-error').textContent.includes('spec.steps')", timeout=30_000
    )
    assert page.text_content("#start-error") == "invalid_argument: spec.steps: expected a value > 0, got 0"

    # A small run from the form: the tiny hopper file, one hyperparameter off its preset.
    _fill(page, "task", "hopper-random")
    page.dispatch_event("#start-form [name=task]", "change")  # the hyperparameters take the task's preset
    assert page.input_value("#start-form [name=w2]") == "1.5"  # hopper-random's preset, from the schema
    for name, value in {
        "dataset": "tiny-hopper.hdf5",
        "steps": "100000",
        "checkpoint_every": "20",
        "log_every": "5",
        "eval_every": "20",
        "eval_episodes": "1",
        "mc_states": "1",
        "noise_sigmas": "0.1",
        "batch_size": "32",
    }.items():
        _fill(page, name, value)
    page.check("#start-form [name=evaluate_in_learner]")
    _start(page)
    page.wait_for_url("**/#/run/*", timeout=30_000)
    run_id = page.url.rsplit("/", 1)[-1]
    assert "hopper-random" in run_id

    # Live curves from WatchRun: the losses and the score gain points.
    page.wait_for_function("() => Number(document.querySelector('#chart-losses').dataset.points) >= 3", timeout=180_000)
    first = int(page.get_attribute("#chart-losses", "data-points") or 0)
    page.wait_for_function(
        f"() => Number(document.querySelector('#chart-losses').dataset.points) > {first}", timeout=180_000
    )
    page.wait_for_function("() => Number(document.querySelector('#chart-score').dataset.points) >= 1", timeout=240_000)
    page.wait_for_function("() => Number(document.querySelector('#chart-value').dataset.points) >= 1", timeout=240_000)
    page.wait_for_function("() => Number(document.querySelector('#chart-noisy').dataset.points) >= 1", timeout=240_000)
    assert page.text_content("#run-state") == "RUNNING"
    assert page.is_visible("text=CSV export")
    if os.environ.get("A2PR_CONSOLE_SCREENSHOT"):
        page.wait_for_function(
            "() => Number(document.querySelector('#chart-score').dataset.points) >= 3", timeout=240_000
        )
        time.sleep(1.0)  # the next redraw
        page.screenshot(path=os.environ["A2PR_CONSOLE_SCREENSHOT"], full_page=True)

    # Stop: STOPPING at once, then STOPPED once the final checkpoint is written and evaluated.
    page.click("#stop")
    page.wait_for_function("() => document.querySelector('#run-state').textContent === 'STOPPED'", timeout=240_000)
    assert page.text_content("#run-error") == ""
    with page.expect_download(timeout=60_000) as download:  # fetched with the token, saved as a file
        page.click("text=CSV export")
    assert download.value.suggested_filename == f"{run_id}.csv"
    csv = Path(download.value.path()).read_text()
    assert csv.startswith("topic,log_time_ns,step") and "/eval/returns" in csv, csv[:200]

    # The runs table shows it, live.
    page.goto(console + "#/")
    row = f"tr[data-run-id='{run_id}']"
    page.wait_for_function(f"() => document.querySelector(\"{row}\")?.textContent.includes('STOPPED')", timeout=30_000)
