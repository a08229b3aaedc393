"""The JUnit, SARIF and HTML reporters: standard parsers read them, SARIF fits the official
schema, HTML is self-contained and shows pictures, and all are deterministic."""

import base64
import io
import json
import re
import xml.etree.ElementTree as ET
from html.parser import HTMLParser
from pathlib import Path

import cv2
import jsonschema
import numpy as np
import pytest

from graspaudit.plugins import get_registry
from graspaudit.reporting import slug
from graspaudit.reporting.html import html_page
from graspaudit.reporting.sarif import artifact_uri, sarif_log
from graspaudit.results import CheckResult, Condition, Picture, Report, Status, threshold

SCHEMA_PATH = Path(__file__).parent / "data" / "sarif-schema-2.1.0.json"
ODD = "<&\"'> Greifer ≥ 5 mm — ü"
CREATED = "2026-12-12T13:00:00+00:00"


def _picture_pixels() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, size=(7, 9, 3), dtype=np.uint8)


def _checks() -> list[CheckResult]:
    edge = CheckResult(
        "edge_grasps", "2", description=f"grasps near edges {ODD}", duration_s=0.3,
        conditions=[
            Condition("edge rate", "<= 0.1", 0.05, Status.PASS),
            Condition(f"hand margin {ODD}", ">= 5 cm", 4.2, Status.WARN, required=False,
                      message=f"close to the hand {ODD}"),
            Condition("worst grasp <script>alert(1)</script>", "<= 0.2", [0.5, np.float32(0.25)], Status.FAIL,
                      message="bell\x07 and <b>bold</b> & more"),
        ],
        metrics={"z": {"b": 1, "a": np.float64(0.5)}, "edge_rate": 0.05, "nan": float("nan")},
        evidence={"scene": "pile-3"},
        pictures=[Picture(f"quality map {ODD}", _picture_pixels(), caption=f"seed 0 {ODD}")])
    crashy = CheckResult("crashy", "1", error=f"ZeroDivisionError: no scenes {ODD}", duration_s=0.01)
    unmeasured = CheckResult("unmeasured", "1", conditions=[threshold("jitter", float("nan"), at_most=1.0),
                                                           threshold("latency", 0.1, at_most=1.0, unit=" s")])
    empty = CheckResult("empty", "1")
    fine = CheckResult("file_safety", "1", conditions=[Condition("no code-running globals", "none", [],
                                                                 Status.PASS)], duration_s=0.02)
    return [edge, crashy, unmeasured, empty, fine]


def _report(checks=None, created=CREATED, inputs=None) -> Report:
    if inputs is None:
        inputs = {"model": {"path": "models/grasp ü.pt", "sha256": "ab" * 32, "format": "torchscript",
                            "kind": "whole-model"},
                  "data": {"path": "scenes/", "sha256": "cd" * 32}}
    return Report(command=f"graspaudit audit models/grasp ü.pt --name '{ODD}'",
                  checks=_checks() if checks is None else checks, inputs=inputs,
                  config={"limits": {"b": 2, "a": 1}}, seed=7, created=created)


def _write(name: str, report: Report) -> str:
    stream = io.StringIO()
    get_registry().reporters[name].write(report, stream)
    return stream.getvalue()


def test_the_three_reporters_are_registered_through_the_hook():
    reporters = get_registry().reporters
    assert {"console", "json", "junit", "sarif", "html"} <= set(reporters)
    for name in ("junit", "sarif", "html"):
        assert reporters[name].name == name and reporters[name].description
        assert _write(name, _report()).strip()


# --- JUnit -----------------------------------------------------------------------------------

def test_junit_parses_and_counts_match_the_report():
    text = _write("junit", _report())
    assert text.isascii()  # non-ASCII travels as character references
    root = ET.fromstring(text.encode("ascii"))
    assert root.tag == "testsuites"
    # edge: 3 conditions (1 FAIL); crashy: its error; unmeasured: 1 ERROR + 1 PASS;
    # empty: judged nothing; file_safety: 1 PASS
    assert {k: root.get(k) for k in ("tests", "failures", "errors", "skipped")} == \
        {"tests": "8", "failures": "1", "errors": "3", "skipped": "0"}
    suites = root.findall("testsuite")
    assert [s.get("name") for s in suites] == ["edge_grasps", "crashy", "unmeasured", "empty", "file_safety"]
    expected = {"edge_grasps": (3, 1, 0), "crashy": (1, 0, 1), "unmeasured": (2, 0, 1), "empty": (1, 0, 1),
                "file_safety": (1, 0, 0)}
    for suite in suites:
        cases = suite.findall("testcase")
        counts = (len(cases), sum(c.find("failure") is not None for c in cases),
                  sum(c.find("error") is not None for c in cases))
        assert counts == expected[suite.get("name")]
        assert (int(suite.get("tests")), int(suite.get("failures")), int(suite.get("errors"))) == counts
        assert all(c.get("classname") == f"graspaudit.{suite.get('name')}" for c in cases)
    assert float(suites[0].get("time")) == pytest.approx(0.3)
    assert sum(float(c.get("time")) for c in suites[0].findall("testcase")) == pytest.approx(0.3, abs=0.002)


def test_junit_maps_each_status_and_keeps_odd_names():
    root = ET.fromstring(_write("junit", _report()).encode("ascii"))
    edge = root.find("testsuite[@name='edge_grasps']")
    cases = {c.get("name"): c for c in edge.findall("testcase")}
    assert set(cases) == {"edge rate", f"hand margin {ODD}", "worst grasp <script>alert(1)</script>"}
    assert list(cases["edge rate"]) == []  # a PASS is a bare testcase
    warn = cases[f"hand margin {ODD}"]
    assert [child.tag for child in warn] == ["system-out"]  # a WARN passes, with its reason
    assert "WARN" in warn.find("system-out").text and f"close to the hand {ODD}" in warn.find("system-out").text
    failure = cases["worst grasp <script>alert(1)</script>"].find("failure")
    assert failure.get("type") == "FAIL" and "<b>bold</b> & more" in failure.get("message")
    assert "\\x07" in failure.text  # a control character XML cannot hold is spelled out
    crashy = root.find("testsuite[@name='crashy']/testcase")
    assert crashy.find("error").get("type") == "ERROR"
    assert f"ZeroDivisionError: no scenes {ODD}" in crashy.find("error").get("message")
    jitter = root.find("testsuite[@name='unmeasured']/testcase[@name='jitter']/error")
    assert jitter is not None and "could not be measured" in jitter.get("message")
    assert root.find("testsuite[@name='empty']/testcase/error") is not None


def test_junit_properties_carry_the_provenance():
    root = ET.fromstring(_write("junit", _report()).encode("ascii"))
    for suite in root.findall("testsuite"):
        props = {p.get("name"): p.get("value") for p in suite.find("properties")}
        assert props["graspaudit.verdict"] == "ERROR" and props["graspaudit.exit_code"] == "5"
        assert props["graspaudit.seed"] == "7" and props["graspaudit.version"]
        assert props["graspaudit.inputs.model.sha256"] == "ab" * 32
        assert props["graspaudit.inputs.data.sha256"] == "cd" * 32
        assert props["graspaudit.created"] == CREATED
        assert list(props) == sorted(props)


def test_junit_of_a_passing_report_has_no_failures():
    checks = [c for c in _checks() if c.check == "file_safety"]
    root = ET.fromstring(_write("junit", _report(checks, inputs={})).encode("ascii"))
    assert (root.get("tests"), root.get("failures"), root.get("errors")) == ("1", "0", "0")
    props = {p.get("name"): p.get("value") for p in root.find("testsuite/properties")}
    assert props["graspaudit.verdict"] == "PASS" and props["graspaudit.exit_code"] == "0"
    assert not any(name.startswith("graspaudit.inputs") for name in props)


# --- SARIF -----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sarif_validator():
    schema = json.loads(SCHEMA_PATH.read_text(encoding="utf-8"))
    assert schema["title"].startswith("Static Analysis Results Format (SARIF) Version 2.1.0")
    assert (schema.get("$id") or schema.get("id")).startswith("https://docs.oasis-open.org/sarif/sarif/v2.1.0/")
    cls = jsonschema.validators.validator_for(schema)  # the draft its "$schema" names
    cls.check_schema(schema)
    return cls(schema)  # no format_checker: formats are not checked


def test_sarif_fits_the_official_schema(sarif_validator):
    log = json.loads(_write("sarif", _report()))
    errors = sorted(sarif_validator.iter_errors(log), key=str)
    assert not errors, [e.message for e in errors]
    # and the validator does reject what the schema forbids
    log["runs"][0]["results"][0]["level"] = "fatal"
    assert not sarif_validator.is_valid(log)
    assert not sarif_validator.is_valid({"version": "2.1.0", "runs": [{"tool": {}}]})


def test_sarif_rules_results_and_levels():
    log = json.loads(_write("sarif", _report()))
    assert log["version"] == "2.1.0" and len(log["runs"]) == 1
    run = log["runs"][0]
    driver = run["tool"]["driver"]
    assert driver["name"] == "graspaudit" and driver["version"]
    rule_ids = [r["id"] for r in driver["rules"]]
    assert len(rule_ids) == len(set(rule_ids)) == 8  # 6 conditions + 2 checks that did not judge
    edge = "graspaudit/edge_grasps/"
    assert rule_ids[:3] == [edge + "edge-rate", edge + slug(f"hand margin {ODD}"), edge + "worst-grasp-script-alert-1-script"]
    assert slug(f"hand margin {ODD}") == "hand-margin-greifer-5-mm-u"
    assert all(r["shortDescription"]["text"] and r["help"]["text"] for r in driver["rules"])
    levels = {r["ruleId"]: r["level"] for r in run["results"]}
    assert levels == {edge + "hand-margin-greifer-5-mm-u": "warning",
                      edge + "worst-grasp-script-alert-1-script": "error",
                      "graspaudit/crashy/check-ran": "error",
                      "graspaudit/unmeasured/jitter": "error",
                      "graspaudit/empty/check-ran": "error"}
    for result in run["results"]:
        assert driver["rules"][result["ruleIndex"]]["id"] == result["ruleId"]
        assert result["locations"][0]["physicalLocation"]["artifactLocation"]["uri"] == "models/grasp%20%C3%BC.pt"
    messages = {r["ruleId"]: r["message"]["text"] for r in run["results"]}
    assert "could not run" in messages["graspaudit/crashy/check-ran"] and ODD in messages["graspaudit/crashy/check-ran"]
    assert "could not run" in messages["graspaudit/unmeasured/jitter"]
    assert run["invocations"] == [{"executionSuccessful": False, "exitCode": 5, "exitCodeDescription": "INCOMPLETE",
                                   "commandLine": _report().command, "startTimeUtc": "2026-12-12T13:00:00Z"}]
    assert run["properties"]["verdict"] == "ERROR"
    assert run["artifacts"][0]["hashes"] == {"sha-256": "ab" * 32}


def test_sarif_of_a_failing_report_ran_successfully(sarif_validator):
    checks = [c for c in _checks() if c.check in ("edge_grasps", "file_safety")]
    log = json.loads(_write("sarif", _report(checks, inputs={})))
    assert sarif_validator.is_valid(log)
    run = log["runs"][0]
    assert run["invocations"][0]["exitCode"] == 1 and run["invocations"][0]["executionSuccessful"] is True
    assert run["properties"]["verdict"] == "FAIL"
    assert [r["level"] for r in run["results"]] == ["warning", "error"]
    assert all("locations" not in r for r in run["results"]) and "artifacts" not in run


def test_sarif_model_uri_is_relative_to_the_working_directory(tmp_path, sarif_validator):
    model = tmp_path / "models" / "m ü.pt"
    assert artifact_uri(model, cwd=tmp_path) == ("models/m%20%C3%BC.pt", True)
    assert artifact_uri("rel/m.pt", cwd=tmp_path) == ("rel/m.pt", True)
    outside = tmp_path.parent / "elsewhere.pt"
    uri, relative = artifact_uri(outside, cwd=tmp_path)
    assert uri == outside.resolve().as_uri() and not relative
    log = sarif_log(_report(inputs={"model": {"path": str(model), "sha256": None}}), cwd=tmp_path)
    assert sarif_validator.is_valid(log)
    location = log["runs"][0]["results"][0]["locations"][0]["physicalLocation"]["artifactLocation"]
    assert location == {"uri": "models/m%20%C3%BC.pt", "uriBaseId": "%SRCROOT%"}


# --- HTML ------------------------------------------------------------------------------------

class _Page(HTMLParser):
    """The text, tags and attributes of a page, as a browser's parser sees them."""

    def __init__(self):
        super().__init__()
        self.text: list[str] = []
        self.tags: list[tuple[str, dict]] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))

    def handle_data(self, data):
        self.text.append(data)


def _parse(page: str) -> _Page:
    parser = _Page()
    parser.feed(page)
    parser.close()
    return parser


def test_html_escapes_every_text_and_shows_it_back():
    page = _write("html", _report())
    assert page.isascii() and page.startswith("<!DOCTYPE html>")
    assert "<script" not in page and "<b>bold</b>" not in page  # markup in names stays text
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in page and "&lt;&amp;&quot;&#x27;&gt;" in page
    parsed = _parse(page)
    text = "".join(parsed.text)
    for expected in (f"hand margin {ODD}", "worst grasp <script>alert(1)</script>", f"close to the hand {ODD}",
                     "bell\x07 and <b>bold</b> & more", f"ZeroDivisionError: no scenes {ODD}",
                     f"grasps near edges {ODD}", f"seed 0 {ODD}", "ab" * 32, "cd" * 32, _report().command):
        assert expected in text, expected
    assert {t for t, _ in parsed.tags} >= {"table", "details", "summary", "img", "figure", "style"}
    assert not any(t in ("script", "link", "iframe", "object") for t, _ in parsed.tags)


def test_html_verdict_versions_config_and_metrics():
    page = _write("html", _report())
    text = "".join(_parse(page).text)
    assert 'verdict: <span class="status s-ERROR">ERROR</span>' in page and "(exit code 5)" in page
    assert ".s-ERROR { background:" in page  # coloured inline, not by a stylesheet link
    assert "graspaudit 0.1.0" in text and "graspaudit.default_plugins.builtin_reporters" in text
    assert '"limits": {\n    "a": 1,\n    "b": 2\n  }' in text  # effective config, keys sorted
    metrics = text[text.index("edge_rate") - 200:]
    assert '"z": {\n    "a": 0.5,\n    "b": 1\n  }' in metrics and '"nan": null' in metrics
    assert text.count("metrics") == len(_report().checks)


def test_html_embeds_each_picture_as_a_png_that_decodes_to_the_same_pixels():
    page = _write("html", _report())
    images = [attrs for tag, attrs in _parse(page).tags if tag == "img"]
    assert len(images) == 1 and images[0]["alt"] == f"quality map {ODD}"
    prefix = "data:image/png;base64,"
    assert images[0]["src"].startswith(prefix)
    png = np.frombuffer(base64.b64decode(images[0]["src"][len(prefix):], validate=True), np.uint8)
    bgr = cv2.imdecode(png, cv2.IMREAD_UNCHANGED)
    assert bgr is not None and bgr.shape == (7, 9, 3)
    np.testing.assert_array_equal(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), _picture_pixels())


def test_html_is_self_contained():
    page = _write("html", _report())
    assert not re.search(r"https?://", page, re.IGNORECASE)
    assert not re.search(r"(src|href)\s*=\s*[\"']?(//|file:)", page, re.IGNORECASE)
    assert "@import" not in page and "url(" not in page
    for tag, attrs in _parse(page).tags:
        assert attrs.get("src", "data:").startswith("data:"), (tag, attrs)
        assert attrs.get("href", "#").startswith("#"), (tag, attrs)


def test_a_picture_that_cannot_be_encoded_does_not_cost_the_report():
    bad = CheckResult("pics", "1", conditions=[Condition("c", "any", 1, Status.PASS)],
                      pictures=[Picture("float", np.zeros((2, 2, 3), np.float32)),
                                Picture("grey", np.full((3, 4), 9, np.uint8))])
    page = html_page(_report([bad]))
    assert "picture could not be shown: a picture must be uint8" in page
    assert page.count('src="data:image/png;base64,') == 1


# --- all three -------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["junit", "sarif", "html"])
def test_the_same_report_writes_the_same_bytes_and_only_the_time_differs(name):
    first, again = _write(name, _report()), _write(name, _report())
    assert first == again
    later = "2027-01-02T03:04:05+00:00"
    other = _write(name, _report(created=later))
    changed = [(a, b) for a, b in zip(first.splitlines(), other.splitlines()) if a != b]
    assert len(first.splitlines()) == len(other.splitlines()) and changed
    for a, b in changed:
        assert ("2026-12-12T13:00:00" in a) and ("2027-01-02T03:04:05" in b), (a, b)
