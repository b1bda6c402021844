r"""``report.html`` of an eval: the metrics beside the paper's, per task type, every example.

One self-contained file (inline CSS and script, nothing fetched): the paper's five
columns in the paper's protocol (ROUGE against one annotation, BLEU against all of a
trajectory's: docs/RESULTS.md) beside Table 1's numbers for the same row, the same
columns per ALFRED task type, and one table row per example (input, the
trajectory's references, the prediction, the automatic error flags of
:mod:`alfsum_jax.error_analysis` for summaries) with filters by task type, error
kind and text. The filters also read the page's ``#task=...&error=...&q=...``
fragment, so a filtered view is a link.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
import html
import json

from alfsum_jax import error_analysis, metrics

# Table 1 of the paper (valid_seen, valid_unseen): R-1 R, R-2 R, R-L F1, BLEU, BLEU-1.
PAPER_TABLE1: dict[tuple[str, str], tuple[tuple[float, ...], tuple[float, ...]]] = {
  ("pddl", "summary"): ((0.628, 0.372, 0.590, 0.624, 0.902), (0.610, 0.358, 0.587, 0.607, 0.890)),
  ("actions", "summary"): (
    (0.610, 0.358, 0.589, 0.604, 0.881),
    (0.630, 0.377, 0.599, 0.647, 0.900),
  ),
  ("pddl", "instructions"): (
    (0.557, 0.325, 0.529, 0.529, 0.866),
    (0.545, 0.310, 0.519, 0.527, 0.869),
  ),
  ("actions", "instructions"): (
    (0.566, 0.329, 0.528, 0.539, 0.854),
    (0.570, 0.338, 0.527, 0.551, 0.867),
  ),
  ("images", "summary"): ((0.582, 0.321, 0.556, 0.550, 0.862), (0.519, 0.265, 0.496, 0.438, 0.779)),
  ("images", "instructions"): (
    (0.540, 0.314, 0.496, 0.501, 0.805),
    (0.536, 0.292, 0.460, 0.438, 0.769),
  ),
  ("images", "pddl"): ((0.923, 0.881, 0.923, 0.854, 0.942), (0.761, 0.597, 0.763, 0.594, 0.824)),
  ("images", "actions"): ((0.858, 0.713, 0.821, 0.652, 0.856), (0.822, 0.654, 0.769, 0.590, 0.812)),
  ("images+pddl", "summary"): (
    (0.606, 0.355, 0.575, 0.587, 0.883),
    (0.571, 0.325, 0.543, 0.527, 0.840),
  ),
  ("images+actions", "summary"): (
    (0.572, 0.321, 0.549, 0.524, 0.843),
    (0.519, 0.269, 0.498, 0.417, 0.785),
  ),
  ("images+pddl", "instructions"): (
    (0.563, 0.329, 0.498, 0.514, 0.830),
    (0.542, 0.286, 0.451, 0.437, 0.792),
  ),
  ("images+actions", "instructions"): (
    (0.554, 0.322, 0.491, 0.501, 0.815),
    (0.539, 0.289, 0.461, 0.434, 0.767),
  ),
}
COLUMNS = [name for name, _ in metrics.PAPER_COLUMNS]


def paper_protocol(result: Mapping) -> list[float]:
  """The five columns in the paper's protocol: ROUGE single-reference, BLEU multi-reference."""
  columns = metrics.paper_protocol(
    metrics.protocol_columns(result, "single"), metrics.protocol_columns(result, "multi")
  )
  return [columns[k] for _, k in metrics.PAPER_COLUMNS]


def task_type(task: str) -> str:
  """``pick_and_place_simple-Pen-None-Desk-313/trial_...`` -> ``pick_and_place_simple``."""
  return task.split("/")[0].split("-")[0]


def per_task_type(rows: Sequence[dict]) -> dict[str, tuple[int, list[float]]]:
  """Per task type: (annotations, the paper-protocol columns over its rows)."""
  out = {}
  for kind in sorted({task_type(r["task"]) for r in rows}):
    subset = [r for r in rows if task_type(r["task"]) == kind]
    refs: dict[str, list[str]] = {}
    for r in subset:
      refs.setdefault(r["task"], []).append(r["reference"])
    out[kind] = (len(subset), paper_protocol(metrics.score_protocols(subset, refs)))
  return out


def flag_rows(rows: Sequence[dict], records_by_id: Mapping[str, dict]) -> list[dict]:
  """``rows`` with ``errors`` (the four automatic flags) where the record is known."""
  flagged, _ = error_analysis.analyze_rows(rows, records_by_id)
  return flagged


def _fmt(values: Sequence[float]) -> str:
  return "".join(f"<td>{v:.3f}</td>" for v in values)


_STYLE = """
body{font:14px/1.4 system-ui,sans-serif;margin:24px;color:#1b1b1b;background:#fff}
h1{font-size:22px;margin:0 0 4px} h2{font-size:17px;margin:24px 0 8px}
table{border-collapse:collapse;margin:4px 0 12px} th,td{border:1px solid #c9c9c9;padding:4px 8px;
vertical-align:top;text-align:left} th{background:#eef1f5} td.num{text-align:right}
.paper td{background:#fbf6e6} .muted{color:#666} .err{color:#a40000;font-weight:600}
.ok{color:#1f6d1f} #examples td:nth-child(3),#examples td:nth-child(4){max-width:420px}
.controls{display:flex;gap:12px;align-items:center;margin:8px 0} .refs div{margin-bottom:3px}
"""

_SCRIPT = """
const rows = Array.from(document.querySelectorAll('#examples tbody tr'));
const task = document.getElementById('task'), err = document.getElementById('error'),
  q = document.getElementById('q'), count = document.getElementById('count');
function apply() {
  let shown = 0;
  const text = q.value.toLowerCase();
  for (const r of rows) {
    const errors = r.dataset.errors.split(' ').filter(Boolean);
    const ok = (!task.value || r.dataset.task === task.value) &&
      (!err.value || (err.value === 'none' ? errors.length === 0 : errors.includes(err.value))) &&
      (!text || r.textContent.toLowerCase().includes(text));
    r.style.display = ok ? '' : 'none';
    shown += ok;
  }
  count.textContent = shown + ' of ' + rows.length + ' examples shown';
  document.body.dataset.shown = shown;
}
const params = new URLSearchParams(location.hash.slice(1));
if (params.get('task')) task.value = params.get('task');
if (params.get('error')) err.value = params.get('error');
if (params.get('q')) q.value = params.get('q');
for (const el of [task, err, q]) el.addEventListener('input', apply);
apply();
"""


def render(
  result: Mapping,
  rows: Sequence[dict],
  *,
  title: str,
  row_key: tuple[str, str] | None,
  split: str,
) -> str:
  """The report of one eval: ``rows`` as ``Evaluator.evaluate`` writes them (``errors`` optional)."""
  esc = html.escape
  ours = paper_protocol(result)
  head = "".join(f"<th>{c}</th>" for c in COLUMNS)
  metric_rows = [f"<tr><td>this run ({result.get('num_examples', len(rows))} annotations)</td>"
                 f"{_fmt(ours)}</tr>"]  # fmt: skip
  paper = PAPER_TABLE1.get(row_key) if row_key else None
  column = {"valid_seen": 0, "valid_unseen": 1}.get(split)
  if paper and column is not None:
    metric_rows.append(f"<tr class='paper'><td>the paper, Table 1 ({esc(split)})</td>"
                       f"{_fmt(paper[column])}</tr>")  # fmt: skip
  note = (
    "" if paper and column is not None else
    "<p class='muted'>The paper reports no row for this input, target and split.</p>"
  )  # fmt: skip

  by_type = per_task_type(rows)
  type_rows = "".join(
    f"<tr><td>{esc(kind)}</td><td class='num'>{n}</td>{_fmt(values)}</tr>"
    for kind, (n, values) in by_type.items()
  )
  refs: dict[str, list[str]] = {}
  for r in rows:
    refs.setdefault(r["task"], []).append(r["reference"])
  flagged = any("errors" in r for r in rows)
  kinds = error_analysis.ERROR_KINDS
  counts = {k: sum(bool(r.get("errors", {}).get(k)) for r in rows) for k in kinds}
  example_rows = []
  for r in rows:
    errors = [k for k in kinds if r.get("errors", {}).get(k)]
    cell = ", ".join(errors) if errors else "none"
    example_rows.append(
      f"<tr data-task='{esc(task_type(r['task']))}' data-errors='{' '.join(errors)}'>"
      f"<td>{esc(task_type(r['task']))}</td><td>{esc(r['input'])}</td>"
      f"<td class='refs'>{''.join(f'<div>{esc(x)}</div>' for x in refs[r['task']])}</td>"
      f"<td>{esc(r['prediction'])}</td>"
      + (f"<td class='{'err' if errors else 'ok'}'>{cell}</td>" if flagged else "")
      + "</tr>"
    )
  task_options = "".join(f"<option value='{esc(k)}'>{esc(k)}</option>" for k in by_type)
  error_filter = ""
  if flagged:
    options = "".join(f"<option value='{k}'>{k} ({counts[k]})</option>" for k in kinds)
    error_filter = (
      "<label>errors <select id='error'><option value=''>any</option>"
      f"<option value='none'>none</option>{options}</select></label>"
    )
  else:
    error_filter = "<select id='error' hidden><option value=''>any</option></select>"
  settings = {k: result[k] for k in ("beam_size", "max_decode_len", "dedup") if k in result}
  return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{esc(title)}</title>
<style>{_STYLE}</style></head><body>
<h1>{esc(title)}</h1>
<p class="muted">split {esc(split)}; {esc(json.dumps(settings))}; loss {result.get("loss", 0):.4f}.
The paper's protocol: ROUGE against one annotation (mean over annotations), BLEU and BLEU-1
against all of a trajectory's annotations.</p>
<h2>Metrics</h2>
<table id="metrics"><thead><tr><th></th>{head}</tr></thead><tbody>{"".join(metric_rows)}</tbody>
</table>{note}
<h2>Per task type</h2>
<table id="task-types"><thead><tr><th>task type</th><th>annotations</th>{head}</tr></thead>
<tbody>{type_rows}</tbody></table>
<h2>Examples</h2>
<div class="controls"><label>task type <select id="task"><option value="">all</option>
{task_options}</select></label>{error_filter}
<label>text <input id="q" type="search" placeholder="words in any column"></label>
<span id="count"></span></div>
<table id="examples"><thead><tr><th>task type</th><th>input</th><th>references</th>
<th>prediction</th>{"<th>errors</th>" if flagged else ""}</tr></thead>
<tbody>{"".join(example_rows)}</tbody></table>
<script>{_SCRIPT}</script>
</body></html>
"""
