"""Finding failures and keeping the view: the metric sort, the metrics' split, tables and histograms that become the
sample list, Find, the view in the page's address (reload, shared link, hostile values) and the keyboard.

The dataset is a copy of the bundled demo (53 objects, train and test) in which one test object's id is hostile
(quotes, ``</script>``, an ``<img onerror>``, ``&`` and ``#``); the model is ``tests.plugin_models:height`` (each
point scored by its height), so every expected number is computed here with ``affviz.core.metrics``.
"""
from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from urllib.parse import parse_qs, quote, urlsplit

import numpy as np
import pytest

from affviz.core.metrics import sample_metrics, summarize
from affviz.formats import open_dataset
from affviz.paths import DEMO_DATASET
from tests.e2e.browser import AffvizPage, AffvizServer
from tests.hang import BROWSER_HANG_MS, BROWSER_HANG_S
from tests.plugin_models import HeightModel

MODEL = "tests.plugin_models:height"
HOSTILE = 'vase "jar" \'</script><img src=x onerror="window.__pwned=1">&sample=mug#top'
SORT_AFF = "pour"   # the height model's worst pour sample is not its worst over all affordances


@pytest.fixture(scope="module")
def demo_copy(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("browse") / "demo"
    shutil.copytree(DEMO_DATASET, root)
    manifest = json.loads((root / "affviz.json").read_text())
    for s in manifest["samples"]:
        if s["id"] == "vase_scopia_jar":
            s["id"] = HOSTILE
    (root / "affviz.json").write_text(json.dumps(manifest))
    return root


@pytest.fixture(scope="module")
def truth(demo_copy):
    """What the page should say, computed here: the dataset and every (sample, affordance) AUC of the model."""
    ds = open_dataset(demo_copy)
    model = HeightModel()
    per_task: dict[str, dict] = {}
    for split in ds.splits:
        for t in ds.tasks(split):
            s = ds.sample(t.sample_id)
            m = sample_metrics(model.predict(s.points, text=t.question), s.labels[t.affordance])
            per_task[t.id] = {"sample_id": t.sample_id, "affordance": t.affordance, "split": split,
                              "object_class": s.object_class, **m}
    auc: dict[tuple[str, str], list[float]] = {}
    for r in per_task.values():
        auc.setdefault((r["sample_id"], r["affordance"]), []).append(r["auc"])
    pair_auc = {k: float(np.nanmean(v)) if np.isfinite(v).any() else float("nan") for k, v in auc.items()}
    return {"ds": ds, "rows": list(per_task.values()), "auc": pair_auc}


@pytest.fixture(scope="module")
def server(demo_copy):
    s = AffvizServer(demo_copy, [MODEL])
    yield s
    s.stop()


# --- helpers ---------------------------------------------------------------------------------------------------
def shown_id(page) -> str:
    return page.sample_text().splitlines()[1].strip()


def wait_facts(page, pattern: str, *, timeout: float = BROWSER_HANG_S) -> str:
    """Wait until the sample facts match ``pattern`` (a regex); returns them."""
    page.page.locator("p", has_text=re.compile(pattern)).first.wait_for(timeout=timeout * 1000)
    return page.sample_text()


def next_sample(page, *, key: str | None = None) -> str:
    """Go one sample on (button, or a key) and return the new sample's id."""
    before = page.sample_text()
    if key:
        page.page.keyboard.press(key)
    else:
        page.click("Next sample")
    page.page.wait_for_function(
        "(old) => { const p = [...document.querySelectorAll('p')].find(e => /Sample \\d+ of \\d+/.test(e.innerText));"
        " return p && p.innerText !== old; }", arg=before)
    return shown_id(page)


def tab_at(context, server, url: str) -> AffvizPage:
    """An ``AffvizPage`` on ``url`` itself (``AffvizPage()`` opens the bare address); close its context after."""
    tab = AffvizPage.__new__(AffvizPage)
    tab.server, tab.context, tab._panel_left = server, context, None
    tab.page = context.new_page()
    tab.page.set_default_timeout(30_000)
    tab.page.goto(url)
    tab.page.wait_for_selector("canvas")
    tab.close_toast()
    return tab


def compute_metrics(page) -> None:
    page.click("Compute dataset metrics")
    page.page.get_by_text(re.compile(r"height on \S+ \(\d+ tasks\)")).first.wait_for(timeout=BROWSER_HANG_MS)


def pick_option(page, label: str, pattern: str) -> str:
    """Choose the option of a dropdown whose text matches ``pattern``; returns its text."""
    page.field(label).click()
    option = page.page.get_by_role("option", name=re.compile(pattern)).first
    option.wait_for()
    text = option.inner_text()
    option.click()
    return text


def query_of(url: str) -> dict[str, list[str]]:
    return parse_qs(urlsplit(url).query, keep_blank_values=True)


def wait_url(page, **want: str) -> dict[str, list[str]]:
    """Wait until the page's address says ``want`` (key=value); returns its query."""
    def ok(url: str) -> bool:
        q = query_of(url)
        return all(q.get(k, [None])[-1] == v for k, v in want.items())
    page.page.wait_for_url(ok, timeout=BROWSER_HANG_MS)
    return query_of(page.page.url)


# --- 7: finding failures -----------------------------------------------------------------------------------------
def test_worst_first_sorts_by_the_affordance_on_screen_and_jumps_to_the_worst(server, open_page, truth):
    ds, auc = truth["ds"], truth["auc"]
    listed = [i for i in ds.ids if ds.split_of(i) == "test" and (i, SORT_AFF) in auc]
    expected = sorted(listed, key=lambda i: (not np.isfinite(auc[(i, SORT_AFF)]), auc[(i, SORT_AFF)]))
    mean_all = {i: np.mean([v for (s, _), v in auc.items() if s == i and np.isfinite(v)] or [np.inf])
                for i in listed}   # what old versions sorted by: the mean over all the sample's affordances
    assert expected[0] != min(listed, key=lambda i: mean_all[i]), "the test needs an affordance where they differ"

    page = open_page(server)
    page.options("Split")
    page.choose("Split", "test")
    page.options("Affordance")
    page.choose("Affordance", SORT_AFF)
    wait_facts(page, rf"Sample 1 of {len(listed)}\b")
    page.click("Next sample")
    wait_facts(page, rf"Sample 2 of {len(listed)}\b")
    compute_metrics(page)
    pick_option(page, "Sort by", r"^height · AUC worst first")
    try:
        facts = wait_facts(page, rf"Sample 1 of {len(listed)}\b", timeout=BROWSER_HANG_S)
    except Exception:  # noqa: BLE001 — said as what the user sees
        raise AssertionError(f"choosing the sort did not jump to the worst sample: {page.sample_text()!r}") from None
    assert shown_id(page) == expected[0], facts
    assert f"AUC {100 * auc[(expected[0], SORT_AFF)]:.1f} on {SORT_AFF}" in facts
    seen = [shown_id(page)] + [next_sample(page) for _ in expected[1:]]
    assert seen == expected


def test_dataset_metrics_default_to_the_test_split(server, open_page, truth):
    test_rows = [r for r in truth["rows"] if r["split"] == "test"]
    on_test = summarize(test_rows)["auc"]
    on_all = summarize(truth["rows"])["auc"]
    assert f"{100 * on_test:.1f}" != f"{100 * on_all:.1f}"

    page = open_page(server)
    compute_metrics(page)
    heading = page.page.get_by_text(re.compile(r"height on \S+ \(\d+ tasks\)")).first.inner_text()
    assert heading == f"height on test ({len(test_rows)} tasks)"
    overall = page.page.locator("tr", has_text=re.compile(r"^\s*overall")).first.inner_text().split()
    assert overall[1] == f"{100 * on_test:.1f}", overall


def test_table_rows_and_histogram_ranges_become_the_sample_list(server, open_page, truth):
    test_rows = [r for r in truth["rows"] if r["split"] == "test"]
    kettle = {(r["sample_id"], r["affordance"]) for r in test_rows if r["object_class"] == "kettle"}
    assert len(kettle) >= 2

    page = open_page(server)
    compute_metrics(page)
    chosen = pick_option(page, "Show the samples of", r"^class kettle ·")
    assert chosen.startswith(f"class kettle · {len(kettle)} · AUC ")
    # "from the metrics": the group's first entry, not the list before it (which may also be "1 of 4": CI failure)
    wait_facts(page, rf"Sample 1 of {len(kettle)} · from the metrics")
    seen = {(shown_id(page), page.field("Affordance").input_value())}
    for _ in range(len(kettle) - 1):
        seen.add((next_sample(page), page.field("Affordance").input_value()))
    assert seen == kettle

    # The histogram's ranges: every count as computed here, and a range becomes the list.
    pairs = {(r["sample_id"], r["affordance"]) for r in test_rows}
    auc = truth["auc"]
    low = {p for p in pairs if 0.4 <= auc[p] < 0.6}
    assert len(low) >= 2
    for lo, hi in ((0.0, 0.2), (0.2, 0.4), (0.4, 0.6), (0.6, 0.8)):
        n = sum(1 for p in pairs if lo <= auc[p] < hi)
        page.button(f"{lo:.1f}–{hi:.1f}: {n}").wait_for()
    page.click(f"0.4–0.6: {len(low)}")
    wait_facts(page, rf"Sample 1 of {len(low)} · from the metrics")
    seen = {(shown_id(page), page.field("Affordance").input_value())}
    for _ in range(len(low) - 1):
        seen.add((next_sample(page), page.field("Affordance").input_value()))
    assert seen == low
    page.click("Show all samples")
    page.page.locator("p", has_text="· from the metrics").wait_for(state="detached")
    assert re.match(r"Sample \d+ of \d+$", page.sample_text().splitlines()[0])


def test_find_is_case_insensitive_and_lists_every_match(server, open_page, truth):
    ds = truth["ds"]
    page = open_page(server)
    page.set_checkbox("Only samples labelled for it", False)
    wait_facts(page, rf"Sample \d+ of {len(ds)}\b")
    matches = [i for i in ds.ids if "kettle" in i.lower()]
    assert len(matches) >= 2
    page.type_into("Find sample id", "KeTTLE")
    wait_facts(page, rf"Sample 1 of {len(matches)}\b")
    seen = [shown_id(page)] + [next_sample(page) for _ in matches[1:]]
    assert seen == matches
    page.page.get_by_text(f"{len(matches)} sample ids contain").wait_for()
    page.type_into("Find sample id", "")
    wait_facts(page, rf"of {len(ds)}\b")


# --- 8: the view in the address, the keyboard ----------------------------------------------------------------------
def _set_up_a_view(page) -> tuple[str, int]:
    """Split test, affordance grasp, the third sample, the model's pane off; returns (sample id, position)."""
    page.options("Split")
    page.choose("Split", "test")
    page.options("Affordance")
    page.choose("Affordance", "grasp")
    # the address follows the facts: once it says grasp and test, "Sample 1 of" is that list's (not the first page's)
    wait_url(page, aff="grasp", split="test")
    wait_facts(page, r"Sample 1 of \d+")
    next_sample(page)
    sid = next_sample(page)
    page.set_checkbox("height", False)
    wait_url(page, sample=sid, aff="grasp", split="test", model="")
    return sid, 3


def _assert_view(page, sid: str, position: int) -> None:
    wait_facts(page, rf"Sample {position} of \d+")
    assert shown_id(page) == sid
    assert page.field("Affordance").input_value() == "grasp"
    assert page.field("Split").input_value() == "test"
    box = page.page.locator("xpath=//label[normalize-space()='height']/following::input[@type='checkbox'][1]")
    assert not box.is_checked()


def test_reload_restores_sample_affordance_split_and_panes(server, open_page):
    page = open_page(server)
    sid, position = _set_up_a_view(page)
    page.page.reload()
    page.page.wait_for_selector("canvas")
    page.close_toast()
    _assert_view(page, sid, position)


def test_every_report_of_a_tab_carries_the_address_it_was_opened_with(server, browser):
    """Reports travel on parallel connections and the server takes the first to arrive: were a later one to carry
    an address the tab wrote since, a late arrival would send the view back there (a CI failure of the reload
    test). Here the reports are held back, so every step asks again; each must name the opened address."""
    from affviz.app.access import PAGE_REPORT_PATH

    context = browser.new_context(viewport={"width": 1280, "height": 640})
    reports: list[str] = []

    def hold_back(route):
        reports.append(query_of(route.request.url)["q"][-1])
        route.abort()

    try:
        context.route(re.compile(re.escape(PAGE_REPORT_PATH) + r"\?"), hold_back)
        tab = tab_at(context, server, server.url + "/?fixedDpr=1")
        wait_facts(tab, r"Sample 1 of \d+")
        next_sample(tab)
        sid = next_sample(tab)
        wait_url(tab, sample=sid)
        assert len(reports) >= 3, reports
        assert set(reports) == {"?fixedDpr=1"}, reports
        context.unroute_all()
        next_sample(tab, key="p")
        third = next_sample(tab)   # the report gets through now: the view stays where the user went
        assert third == sid and wait_url(tab, sample=sid)
    finally:
        context.close()


def test_shared_link_opens_the_same_view_in_another_browser(server, open_page, browser):
    page = open_page(server)
    sid, position = _set_up_a_view(page)
    link = page.page.url
    other = browser.new_context(viewport={"width": 1280, "height": 640})   # no cookies, nothing shared
    try:
        _assert_view(tab_at(other, server, link), sid, position)
    finally:
        other.close()


def test_keyboard_next_previous_sample_and_next_affordance(server, open_page):
    page = open_page(server)
    first = shown_id(page)
    second = next_sample(page, key="n")
    assert second != first and "Sample 2 of" in page.sample_text()
    assert next_sample(page, key="p") == first
    labelled = page.sample_text().split("labelled:")[1].split("\n")[0].strip().split(", ")
    aff = page.field("Affordance").input_value()
    assert len(labelled) >= 2 and aff in labelled
    page.page.keyboard.press("t")
    want = labelled[(labelled.index(aff) + 1) % len(labelled)]
    page.page.wait_for_function(
        "([el, v]) => el.value === v", arg=[page.field("Affordance").element_handle(), want])
    assert shown_id(page) == first
    page.page.keyboard.press("Shift+T")
    page.page.wait_for_function(
        "([el, v]) => el.value === v", arg=[page.field("Affordance").element_handle(), aff])


def test_hostile_values_in_the_address_break_nothing(server, open_page, browser):
    page = open_page(server)
    # A made-up sample and affordance: said plainly, nothing run, the first sample shown.
    page.page.goto(server.url + "/?fixedDpr=1&sample=" + quote('"><img src=x onerror="window.__pwned=2">')
                   + "&aff=" + quote("</script><script>window.__pwned=3</script>"))
    page.page.wait_for_selector("canvas")
    page.close_toast()
    page.notification("Not in this dataset").wait_for()
    wait_facts(page, r"Sample 1 of \d+")
    assert page.page.evaluate("() => window.__pwned") is None
    # A real sample whose id is hostile: shown, written into the address exactly, restored by a reload.
    page.page.goto(server.url + "/?fixedDpr=1&sample=" + quote(HOSTILE, safe=""))
    page.page.wait_for_selector("canvas")
    page.close_toast()
    page.page.get_by_text("</script><img src=x", exact=False).first.wait_for()
    q = wait_url(page, sample=HOSTILE, aff="contain")
    assert q["fixedDpr"] == ["1"]
    page.page.reload()
    page.page.wait_for_selector("canvas")
    page.page.get_by_text("</script><img src=x", exact=False).first.wait_for()
    assert shown_id(page) == HOSTILE
    assert page.page.evaluate("() => window.__pwned") is None
    assert page.page.locator("img[src='x']").count() == 0


def test_the_address_keeps_the_access_token(demo_copy, browser):
    token = "t0ken-for-the-address-test"
    srv = AffvizServer(demo_copy, [MODEL], extra_args=("--token", token))
    try:
        context = browser.new_context(viewport={"width": 1280, "height": 640})
        page = context.new_page()
        page.set_default_timeout(30_000)
        page.goto(f"{srv.url}/?token={token}&fixedDpr=1")
        page.get_by_text(re.compile(r"Sample 1 of \d+")).first.wait_for()
        page.wait_for_url(lambda u: "sample" in query_of(u), timeout=BROWSER_HANG_MS)
        q = query_of(page.url)
        assert q["token"] == [token] and q["fixedDpr"] == ["1"]
        context.close()
    finally:
        srv.stop()
