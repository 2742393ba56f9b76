// Identification (§3.3): a free-vibration test for Kd and c, a static staircase for θ/ΔP and Kc,
// on a rig in real time or simulated; the results beside the report's Table 3.2, and saving them
// as a rig's parameters.

import {
  $, api, el, fmt, toast, presets, waitForRun, readNumber, readNumberList, setInvalid, metricLabel, fmtMetric, IDENTIFICATION, ready,
} from './common.js';
import { enumValues } from './contract.js';

let identified = null;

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

async function identify(event) {
  event.preventDefault();
  $('#identify-error').textContent = '';
  const [initial, e1] = readNumber($('#id-initial'));
  setInvalid($('#id-initial'), e1);
  const [hold, e2] = readNumber($('#id-hold'));
  setInvalid($('#id-hold'), e2);
  const [steps, e3] = readNumberList($('#id-dp'));
  setInvalid($('#id-dp'), e3);
  if (e1 || e2 || e3) { $('#identify-error').textContent = 'Fix the marked fields first.'; return; }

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
  const preset = (await presets())[muscle];
  const button = $('#run-identification');
  button.disabled = true;
  identified = null;
  $('#save-parameters').disabled = true;
  try {
    const free = await launch(base, { kind: 'free_vibration', initial_deg: initial }, 3);
    showTable(preset, free, null);
    const stat = await launch(base, { kind: 'static', dp_psi: steps, hold_s: hold }, steps.length * hold);
    showTable(preset, free, stat);
    identified = {
      kd_nm_per_rad: free.identification.kd_nm_per_rad,
      c_nm_s_per_rad: free.identification.c_nm_s_per_rad,
      kc_m3: stat.identification.kc_m3,
      theta_per_dp_rad_per_pa: stat.identification.theta_per_dp_rad_per_pa,
      source_runs: [free.id, stat.id],
    };
    $('#identify-progress').textContent = `${muscle.toUpperCase()}: done`;
    $('#save-parameters').disabled = false;
  } catch (e) {
    $('#identify-error').textContent = e.message;
    $('#identify-progress').textContent = '';
  } finally {
    button.disabled = false;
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
  if (!identified) return;
  const rig = $('#save-rig').value;
  try {
    await api(`/rigs/${rig}/parameters`, { method: 'PUT', body: identified });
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
// The muscles from the API's contract (`MuscleId`), then the chosen one's Table 3.2.
ready().then((doc) => {
  $('#id-muscle').replaceChildren(...enumValues(doc, 'MuscleId').map((m) => el('option', { value: m }, m)));
}).catch((e) => toast(`Cannot read the API's contract: ${e.message}`, { error: true }))
  .then(() => presets()).then((all) => showTable(all[$('#id-muscle').value], null, null));
$('#id-muscle').addEventListener('change', async () => showTable((await presets())[$('#id-muscle').value], null, null));
showSaved();
