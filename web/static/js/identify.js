// Identification (§3.3): a free-vibration test for Kd and c, a static staircase for θ/ΔP and Kc
// (either or both), on a rig in real time or simulated; the results beside the report's Table 3.2,
// the free decay the fit comes from with its fitted envelope, and saving them as a rig's
// parameters. What the page shows comes from the archive (the latest run of each test, and the
// past ones), so a reload keeps it.

import {
  $, api, el, fmt, toast, presets, waitForRun, readNumber, readNumberList, setInvalid, metricLabel, fmtMetric, IDENTIFICATION, ready,
} from './common.js';
import { enumValues } from './contract.js';
import { timePlot } from './plots.js';

/** The runs the table shows: the free-vibration one and the static one (null: none yet). */
const shown = { free: null, stat: null };
let decayPlot = null;
/** Whether tests are running: nothing is saved until they all end. */
let running = false;

function pct(a, b) {
  if (a === undefined || b === undefined || !b) return '–';
  const d = ((a - b) / Math.abs(b)) * 100;
  return `${d > 0 ? '+' : ''}${fmt(d, 2)} %`;
}

function runLink(id) { return el('a', { href: `/runs/${id}` }, `run ${id}`); }

function showTable(preset, free, stat) {
  const table = preset.free_vibration;
  // Table 3.2 prints θ/ΔP negative (its encoder counted the other way); the sign convention here is positive.
  const rows = [
    ['kd_nm_per_rad', free, table.kd_nm_per_rad],
    ['c_nm_s_per_rad', free, table.c_nm_s_per_rad],
    ['period_s', free, preset.pi.period_s],
    ['damping_ratio', free, preset.pi.damping_ratio],
    ['theta_per_dp_rad_per_pa', stat, Math.abs(table.theta_per_dp_rad_per_pa)],
    ['kc_m3', stat, preset.pi.kc_m3],
  ];
  $('#identify-table tbody').replaceChildren(...rows.map(([key, run, reference]) => {
    const value = run ? run.identification[key] : undefined;
    const label = key === 'theta_per_dp_rad_per_pa' ? '|θ/ΔP| (rad/Pa)' : metricLabel(key, IDENTIFICATION);
    return el('tr', { 'data-parameter': key }, el('th', { scope: 'row' }, label),
      el('td', { class: 'num identified' }, fmtMetric(key, value, IDENTIFICATION)),
      el('td', { class: 'num' }, fmtMetric(key, reference, IDENTIFICATION)),
      el('td', { class: 'num' }, value === undefined || value === null ? '–' : pct(value, reference)),
      el('td', {}, run ? runLink(run.id) : '–'));
  }));
}

async function launch(base, reference, duration) {
  const body = { ...base, reference, duration_s: duration };
  const { run_id: id } = await api('/experiments', { method: 'POST', body });
  $('#identify-progress').textContent = `${reference.kind} test: run ${id}…`;
  const run = await waitForRun(id);
  if (run.status !== 'completed') throw new Error(`run ${id} ended ${run.status}`);
  return run;
}

/** The parameters to save: the free vibration's Kd and c, with the static test's Kc and θ/ΔP if shown. */
function identified() {
  const { free, stat } = shown;
  if (!free || !free.identification.kd_nm_per_rad) return null;
  const values = { kd_nm_per_rad: free.identification.kd_nm_per_rad, c_nm_s_per_rad: free.identification.c_nm_s_per_rad };
  if (stat && stat.identification.kc_m3) {
    Object.assign(values, { kc_m3: stat.identification.kc_m3, theta_per_dp_rad_per_pa: stat.identification.theta_per_dp_rad_per_pa });
  }
  return { ...values, source_runs: [free.id, ...(stat && values.kc_m3 ? [stat.id] : [])] };
}

/** Shows the runs in `shown`: the table (against the muscle's Table 3.2), the decay, Save. */
async function showRuns() {
  const muscle = (shown.free || shown.stat || {}).muscle || $('#id-muscle').value;
  const preset = (await presets())[muscle];
  if (preset) showTable(preset, shown.free, shown.stat);
  $('#save-parameters').disabled = running || !identified();
  await showDecay(shown.free);
}

/** The free decay of run `run`: its measured θ and the envelope of its identified ζ and ωn. */
async function showDecay(run) {
  $('#decay').hidden = !run;
  if (!run) return;
  const body = await api(`/runs/${run.id}/samples?max_points=2000`);
  const t = body.t_s;
  const theta = body.theta_deg;
  const { damping_ratio: zeta, natural_frequency_hz: fn } = run.identification;
  // The envelope starts at the released angle (the first sample) and decays at ζ·ωn.
  const start = t.length ? t[0] : 0;
  const theta0 = theta.length ? Math.abs(theta[0]) : 0;
  const rate = zeta && fn ? zeta * 2 * Math.PI * fn : null;
  const upper = t.map((x) => (rate === null ? null : theta0 * Math.exp(-rate * (x - start))));
  const lower = upper.map((v) => (v === null ? null : -v));
  if (!decayPlot) {
    decayPlot = timePlot($('#plot-decay'), { yLabel: 'angle (°)', height: 220, series: [
      { label: 'θ measured', stroke: '#0b5cad', width: 2 },
      { label: 'fitted envelope +', stroke: '#c0392b', dash: [6, 4] },
      { label: 'fitted envelope −', stroke: '#c0392b', dash: [6, 4] }] });
  }
  decayPlot.setData([t, theta, upper, lower]);
  $('#decay-run').replaceChildren(runLink(run.id), rate === null ? ' (no fit: too few swings)' : ` ζ ${fmt(zeta, 4)}, fn ${fmt(fn, 3)} Hz`);
  $('#decay').dataset.run = String(run.id);
  $('#decay').dataset.points = String(t.length);
  $('#decay').dataset.envelope = String(upper.filter((v) => v !== null).length);
}

/** The newest completed run of reference kind `kind` on `muscle`, from the archive (null: none). */
async function latest(kind, muscle) {
  const { runs } = await api(`/runs?reference=${kind}&status=completed&muscle=${encodeURIComponent(muscle)}&limit=1`);
  return runs[0] || null;
}

/** The table and decay from the archive: the newest run of each test for the muscle chosen. */
async function fromArchive() {
  const muscle = $('#id-muscle').value;
  [shown.free, shown.stat] = await Promise.all([latest('free_vibration', muscle), latest('static', muscle)]);
  await showRuns();
}

/** The past identification runs, newest first, each with what it found; "Show" puts it in the table. */
async function showHistory() {
  const lists = await Promise.all(['free_vibration', 'static'].map((kind) => api(`/runs?reference=${kind}&limit=20`)));
  const runs = lists.flatMap((l) => l.runs).sort((a, b) => b.id - a.id).slice(0, 20);
  const found = (r) => (r.reference_kind === 'free_vibration'
    ? `Kd ${fmtMetric('kd_nm_per_rad', r.identification.kd_nm_per_rad, IDENTIFICATION)} N·m/rad, c ${fmtMetric('c_nm_s_per_rad', r.identification.c_nm_s_per_rad, IDENTIFICATION)} N·m·s/rad`
    : `Kc ${fmtMetric('kc_m3', r.identification.kc_m3, IDENTIFICATION)} m³`);
  $('#identify-history').replaceChildren(...runs.map((r) => el('li', { 'data-run': r.id, 'data-kind': r.reference_kind },
    runLink(r.id), ` ${r.reference_kind === 'free_vibration' ? 'free vibration' : 'static staircase'}, ${r.muscle}, `
      + `${r.rig ? `rig ${r.rig}` : r.mode}, ${new Date(r.created_at).toLocaleString()}: `
      + `${r.status === 'completed' ? found(r) : r.status} `,
    r.status === 'completed' ? el('button', { type: 'button', class: 'link', onclick: () => {
      shown[r.reference_kind === 'free_vibration' ? 'free' : 'stat'] = r;
      showRuns();
    } }, 'show') : '')));
  if (!runs.length) $('#identify-history').replaceChildren(el('li', { class: 'hint' }, 'none yet'));
}

async function identify(event) {
  event.preventDefault();
  $('#identify-error').textContent = '';
  const [initial, e1] = readNumber($('#id-initial'));
  setInvalid($('#id-initial'), e1);
  const [hold, e2] = readNumber($('#id-hold'));
  setInvalid($('#id-hold'), e2);
  const [steps, e3] = readNumberList($('#id-dp'));
  setInvalid($('#id-dp'), e3);
  const tests = $('#id-tests').value;
  const free = tests !== 'static';
  const stat = tests !== 'free_vibration';
  // Only the fields of the tests chosen must be right.
  if ((free && e1) || (stat && (e2 || e3))) { $('#identify-error').textContent = 'Fix the marked fields first.'; return; }

  const target = $('#id-target').value;
  let base;
  let muscle;
  if (target === 'simulate') {
    muscle = $('#id-muscle').value;
    base = { mode: 'simulate', muscle };
  } else {
    const rig = target.slice(4);
    muscle = (await api(`/rigs/${rig}`)).muscle;
    base = { mode: 'realtime', rig };
    $('#save-rig').value = rig;
  }
  const button = $('#run-identification');
  button.disabled = true;
  running = true;
  $('#save-parameters').disabled = true;
  try {
    if (free) {
      shown.free = await launch(base, { kind: 'free_vibration', initial_deg: initial }, 3);
      if (shown.stat && shown.stat.muscle !== muscle) shown.stat = null;
      await showRuns();
    }
    if (stat) {
      shown.stat = await launch(base, { kind: 'static', dp_psi: steps, hold_s: hold }, steps.length * hold);
      if (shown.free && shown.free.muscle !== muscle) shown.free = null;
      await showRuns();
    }
    $('#identify-progress').textContent = `${muscle.toUpperCase()}: done`;
  } catch (e) {
    $('#identify-error').textContent = e.message;
    $('#identify-progress').textContent = '';
  } finally {
    button.disabled = false;
    running = false;
    $('#save-parameters').disabled = !identified();
    showHistory().catch((e) => toast(`Past identifications: ${e.message}`, { error: true }));
  }
}

async function showSaved() {
  const rig = $('#save-rig').value;
  if (!rig) return;
  try {
    const saved = await api(`/rigs/${rig}/parameters`);
    const p = saved.parameters;
    $('#saved-parameters').textContent = p
      ? `Rig ${rig} has Kd ${fmt(p.kd_nm_per_rad, 3)} N·m/rad, c ${fmt(p.c_nm_s_per_rad, 4)} N·m·s/rad${p.kc_m3 ? `, Kc ${fmt(p.kc_m3, 4)} m³` : ''} (saved ${new Date(saved.saved_at).toLocaleString()}).`
      : `Rig ${rig} has no saved parameters yet (it uses its muscle's Table 3.2 values).`;
  } catch (e) {
    $('#saved-parameters').textContent = e.message;
  }
}

async function save() {
  const body = identified();
  if (!body) return;
  const rig = $('#save-rig').value;
  try {
    await api(`/rigs/${rig}/parameters`, { method: 'PUT', body });
    toast(`Saved as rig ${rig}'s parameters`);
    await showSaved();
  } catch (e) {
    toast(`Not saved: ${e.message}`, { error: true });
  }
}

$('#identify-form').addEventListener('submit', identify);
$('#save-parameters').addEventListener('click', save);
$('#save-rig').addEventListener('change', showSaved);
$('#id-target').addEventListener('change', () => { $('#id-muscle').disabled = $('#id-target').value !== 'simulate'; });
$('#id-tests').addEventListener('change', () => {
  $('#run-identification').textContent = { both: 'Run both tests', free_vibration: 'Run the free vibration', static: 'Run the static staircase' }[$('#id-tests').value];
});
// The muscles from the API's contract (`MuscleId`), then what the archive holds for the chosen one.
ready().then((doc) => {
  $('#id-muscle').replaceChildren(...enumValues(doc, 'MuscleId').map((m) => el('option', { value: m }, m)));
}).catch((e) => toast(`Cannot read the API's contract: ${e.message}`, { error: true }))
  .then(fromArchive).catch((e) => toast(`Cannot read the archive: ${e.message}`, { error: true }));
$('#id-muscle').addEventListener('change', () => fromArchive().catch((e) => toast(e.message, { error: true })));
showSaved();
showHistory().catch((e) => toast(`Past identifications: ${e.message}`, { error: true }));
