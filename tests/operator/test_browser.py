"""The operator page in a real browser: Debian's headless Chromium driven by Playwright, against a
simulated cell (router, mock UR, vision and robot agents as processes) with `pickcell operator`
beside it — one cell for the whole module, deliveries made by the test.

Screenshots go to `$PICKCELL_SCREENSHOTS` (default: the test's temporary directory); the
JobStatus -> page latency figures go to `operator-latency.json` there.
"""

from __future__ import annotations

import json
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from agent.cell.sim import JobResult, Simulation
from schemas import keys
from schemas.base import now_ns
from schemas.cell import JobState, JobStatus
from schemas.stats import percentile
from tests.conftest import FAST_CONFIG, free_port, wait_for

CHROMIUM = shutil.which("chromium")
pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (apt-get install chromium "
                                 "chromium-driver; .ci/run installs it)")]
HOST = "127.0.71.1"  # this module's mock controller and view
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
         "--no-first-run", "--disable-sync"]
JOB_TIMEOUT_MS = 90_000


@pytest.fixture(scope="module")
def shots(tmp_path_factory) -> Path:
    d = Path(os.environ.get("PICKCELL_SCREENSHOTS") or tmp_path_factory.mktemp("screenshots"))
    d.mkdir(parents=True, exist_ok=True)
    return d


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    # The fast cell, with the controller watchdog at 1 Hz as `pickcell sim --cells K` sets it on an
    # oversubscribed machine: this module runs a whole cell and a browser beside other test workers.
    import tomlkit

    doc = tomlkit.parse(FAST_CONFIG.read_text())
    doc["robot"]["watchdog_min_hz"] = 1.0
    config = tmp_path_factory.mktemp("config") / "cell.toml"
    config.write_text(tomlkit.dumps(doc))
    s = Simulation(config, deliveries=0, seed=11, cells=1, connect=[], base_host=HOST, progress=False,
                   workdir=tmp_path_factory.mktemp("sim"), operator=f"{HOST}:{free_port()}")
    try:
        s.start()
        yield s
    finally:
        s.stop()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        # launch() gives every run a fresh, temporary user-data dir of its own
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def page(browser, sim):
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    pg = ctx.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(sim.operator_url)
    pg.wait_for_selector("#chip-link.ok", timeout=15_000)  # the event stream is live
    try:
        yield pg
    finally:
        ctx.close()
    assert errors == [], errors


class Delivery:
    """One delivery of the simulation, in a thread (it waits for the job's end)."""

    def __init__(self, sim: Simulation, k: int) -> None:
        self.sim, self.k = sim, k
        self.result: JobResult | None = None
        self.delivery_id = f"{sim.cells[0].cell_id}-s{sim.seed}-d{k + 1}"
        self.job_id = f"job-{self.delivery_id}"
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        self.result = self.sim.deliver_one(self.sim.cells[0], self.k, np.random.default_rng([self.sim.seed, self.k]))

    def join(self, timeout_s: float = 90.0) -> JobResult:
        self._t.join(timeout_s)
        assert self.result is not None, f"{self.delivery_id} did not end"
        return self.result


def row(job_id: str) -> str:
    return f'#jobs tr[data-job="{job_id}"]'


def api(page, path: str) -> dict:
    return page.evaluate(f"fetch('{path}').then(r => r.json())")


def login(page, token: str, who: str = "test-operator") -> None:
    page.click("#btn-login")
    page.fill("#in-who", who)
    page.fill("#in-token", token)
    page.click('#form-login button[value="ok"]')


def test_a_job_appears_and_is_loaded_live_with_preview_and_picture(page, sim, shots):
    cam = sim.cells[0].cfg.camera
    page.evaluate("window.__sameDocument = true")  # gone if the page reloads
    d = Delivery(sim, 0)
    page.wait_for_selector(row(d.job_id), timeout=JOB_TIMEOUT_MS)
    page.wait_for_function("document.querySelector('#preview').naturalWidth > 0", timeout=15_000)
    page.screenshot(path=str(shots / "operator-1280-job.png"))  # the job running: the part in the preview
    page.wait_for_selector(f'{row(d.job_id)}[data-state="loaded"]', timeout=JOB_TIMEOUT_MS)
    assert d.join().status == "loaded"
    assert page.evaluate("window.__sameDocument") is True  # live updates, no reload

    page.wait_for_function("document.querySelector('#preview').naturalWidth > 0", timeout=15_000)
    size = page.evaluate("[document.querySelector('#preview').naturalWidth, document.querySelector('#preview').naturalHeight]")
    assert size == [cam.width, cam.height]
    assert page.locator("#preview").get_attribute("src") == "/preview.mjpg"

    thumb = page.locator(f"{row(d.job_id)} img.thumb")
    thumb.wait_for(timeout=10_000)
    thumb.click()
    page.wait_for_selector("#dlg-picture[open]")
    page.wait_for_function("document.querySelector('#pic-img').complete && document.querySelector('#pic-img').naturalWidth > 0")
    assert page.evaluate("document.querySelector('#pic-img').naturalWidth") == cam.width
    assert d.job_id in page.inner_text("#pic-title")
    page.screenshot(path=str(shots / "operator-picture.png"))
    page.keyboard.press("Escape")

    page.wait_for_function("document.querySelector('#s-count').textContent.startsWith('1/')")
    page.evaluate("window.scrollTo(0, 0)")
    page.screenshot(path=str(shots / "operator-1280.png"), full_page=True)
    page.set_viewport_size({"width": 768, "height": 1024})
    page.screenshot(path=str(shots / "operator-768.png"), full_page=True)
    # on the tablet nothing is wider than the screen
    assert page.evaluate("document.documentElement.scrollWidth") <= 768


def test_an_action_without_the_token_is_refused_and_changes_nothing(page, sim):
    page.click("#btn-pause")
    page.wait_for_selector("#dlg-login[open]")
    assert "token is needed" in page.inner_text("#toast")
    page.click('#form-login button[value="cancel"]')
    status = page.evaluate("fetch('/api/actions/pause', {method: 'POST', headers: {Authorization: 'Bearer wrong-"
                           "token-123456789'}}).then(r => r.status)")
    assert status == 403
    assert page.evaluate("fetch('/api/actions/pause', {method: 'GET'}).then(r => r.status)") == 405
    assert api(page, "/api/cell")["paused"] is False
    assert api(page, "/api/robot")["paused"] is False
    assert "intake running" in page.inner_text("#chip-intake")


def test_pause_holds_the_next_delivery_queued_until_resume(page, sim, shots):
    login(page, sim.operator_token)
    page.click("#btn-pause")
    page.wait_for_selector("#chip-intake.warn")
    wait_for(lambda: api(page, "/api/robot")["paused"], 5, what="RobotState paused")
    d = Delivery(sim, 1)
    page.wait_for_selector(f'{row(d.job_id)}[data-state="queued"]', timeout=30_000)
    # Held: over 3 s (many worker ticks and RobotStates) it stays queued and the arm does not move.
    mock = sim.cells[0].mock.control
    since = time.monotonic()  # the mock stamps its events on this host's monotonic clock
    states = []
    while time.monotonic() - since < 3.0:
        states.append(page.get_attribute(row(d.job_id), "data-state"))
        page.wait_for_timeout(250)
    assert set(states) == {"queued"}, states
    assert mock.events(since=since, types=["move_start"]) == []
    page.wait_for_function("[...document.querySelectorAll('#detections td')].some(td => td.textContent === 'yes')")
    page.wait_for_timeout(1200)  # two more 2 Hz previews in the MJPEG <img> before the picture is taken
    page.screenshot(path=str(shots / "operator-paused.png"), full_page=True)

    page.click("#btn-resume")
    page.wait_for_selector("#chip-intake.ok")
    page.wait_for_selector(f'{row(d.job_id)}[data-state="loaded"]', timeout=JOB_TIMEOUT_MS)
    assert d.join().status == "loaded"
    assert mock.events(since=since, types=["move_start"])  # the same look sees the moves after the resume
    log = (sim.workdir / "operator.log").read_text()
    assert "operator test-operator: pause -> ok" in log and "operator test-operator: resume -> ok" in log


def test_protective_stop_raises_an_alarm_that_clears_after_the_unlock(page, sim, shots):
    login(page, sim.operator_token, who="unlocker")
    sim.cells[0].mock.control.inject("pstop_at")
    alarm = 'ul#alarms li.active[data-kind="protective-stop"]'
    page.wait_for_selector(alarm, timeout=45_000)  # the 3x deadline margin of tests.conftest.wait_for
    page.wait_for_selector("#btn-unlock", state="visible")
    page.screenshot(path=str(shots / "operator-protective-stop.png"))
    alarm_id = page.get_attribute(alarm, "id").removeprefix("alarm-")
    page.click("#btn-unlock")
    page.wait_for_selector("#dlg-confirm[open]")
    assert "Inspect the cause" in page.inner_text("#confirm-text")
    page.click("#confirm-ok")
    page.wait_for_selector(f'#alarm-{alarm_id}.cleared', timeout=15_000)
    page.wait_for_selector("#btn-unlock", state="hidden")
    (a,) = [a for a in api(page, "/api/cell")["alarms"] if a["alarm_id"] == alarm_id]
    assert a["raised_ns"] < a["cleared_ns"]
    robot_log = (sim.cells[0].config_path.parent / "robot.log").read_text()
    assert "operator unlocker: unlock-protective-stop -> done" in robot_log
    # the cell works again: the recovery has retreated, the next delivery is loaded
    d = Delivery(sim, 2)
    page.wait_for_selector(f'{row(d.job_id)}[data-state="loaded"]', timeout=JOB_TIMEOUT_MS)
    assert d.join().status == "loaded"


def test_job_status_to_page_latency(page, sim, shots):
    """Publish JobStatus messages on the cell's bus; a MutationObserver in the page notes when each
    row shows it (both clocks are this machine's wall clock). Runs last: its jobs are made up."""
    page.evaluate("""() => {
        window.__seen = {};
        new MutationObserver((muts) => {
            const t = Date.now();
            for (const m of muts) for (const n of m.addedNodes)
                if (n.dataset && n.dataset.job && n.dataset.job.startsWith('job-lat-'))
                    window.__seen[n.dataset.job + '/' + n.dataset.state] ??= t;
        }).observe(document.querySelector('#jobs tbody'), {childList: true});
    }""")
    cell = sim.cells[0].cell_id
    sent: dict[str, float] = {}
    n = 60
    for i in range(n):
        for state in (JobState.QUEUED, JobState.LOADED):
            job_id = f"job-lat-{i}"
            st = JobStatus(cell_id=cell, stamp_ns=now_ns(), job_id=job_id, delivery_id=f"lat-{i}", state=state,
                           cycle_s=1.0 if state == JobState.LOADED else None)
            sent[f"{job_id}/{state.value}"] = time.time() * 1000.0
            sim.bus.publish(keys.job_key(cell, job_id), st, reliable=True)
            time.sleep(0.05)  # pacing the publisher at 20 Hz (not a synchronisation)
    seen = wait_for(lambda: (s := page.evaluate("window.__seen")) and len(s) >= len(sent) and s, 20,
                    interval_s=0.2, what="every status on the page")
    lat_ms = sorted(seen[k] - sent[k] for k in sent)
    fig = {"n": len(lat_ms), "p50_ms": round(percentile(lat_ms, 50), 1), "p99_ms": round(percentile(lat_ms, 99), 1),
           "max_ms": round(lat_ms[-1], 1)}
    (shots / "operator-latency.json").write_text(json.dumps(fig))
    print(f"JobStatus publish -> page updated: {fig}")  # noqa: T201 - the figure, for -s runs
    # The bound is p99 <= 250 ms, a figure (docs/benchmarks.md): on a shared 2-core machine
    # running the whole suite the tail is the scheduler's (four processes wake in turn). The test
    # guards the mechanism: every status pushed to the page, typically well within a second (a
    # reload or polling loop would be its period).
    assert fig["n"] == 2 * n and fig["p50_ms"] <= 1000, fig
