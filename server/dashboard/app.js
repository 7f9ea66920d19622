// The opesel dashboard: a dependency-free script that draws each page from the coordinator's
// /v1 API. The bearer token is kept in sessionStorage (this tab only) and sent as the
// Authorization header; without a valid token only the sign-in form is shown. Pages are plain
// URLs (/, /studies/ID, /datasets/ID, /workers), every element is built with the DOM API (no
// HTML strings), and polling runs at most once per second.
'use strict';

(function () {
  const TOKEN_KEY = 'opesel.token';
  const PAGE_SIZE = 20;
  const main = document.getElementById('main');
  const nav = document.getElementById('nav');

  // ---- small helpers ------------------------------------------------------------------

  /** Builds an element: h('a', {href: '/'}, 'text', child, ...). */
  function h(tag, attrs, ...children) {
    const el = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (v === null || v === undefined || v === false) continue;
      if (k === 'class') el.className = v;
      else if (k === 'text') el.textContent = v;
      else if (k.startsWith('on')) el.addEventListener(k.slice(2), v);
      else el.setAttribute(k, v === true ? '' : String(v));
    }
    append(el, children);
    return el;
  }

  function append(el, children) {
    for (const c of children.flat(Infinity)) {
      if (c === null || c === undefined || c === false) continue;
      el.append(c instanceof Node ? c : document.createTextNode(String(c)));
    }
    return el;
  }

  const SVG_NS = 'http://www.w3.org/2000/svg';
  function s(tag, attrs, ...children) {
    const el = document.createElementNS(SVG_NS, tag);
    for (const [k, v] of Object.entries(attrs || {})) el.setAttribute(k, String(v));
    append(el, children);
    return el;
  }

  function num(v, digits) {
    if (v === null || v === undefined || !Number.isFinite(v)) return '—';
    return v.toFixed(digits === undefined ? 4 : digits);
  }

  function int(v) {
    return v === null || v === undefined ? '—' : Number(v).toLocaleString('en');
  }

  function time(ms) {
    if (ms === null || ms === undefined) return '—';
    return new Date(ms).toLocaleString();
  }

  function ago(ms) {
    if (ms === null || ms === undefined) return '—';
    const s = Math.max(0, Math.round((Date.now() - ms) / 1000));
    if (s < 60) return s + ' s ago';
    if (s < 3600) return Math.round(s / 60) + ' min ago';
    return Math.round(s / 3600) + ' h ago';
  }

  function duration(seconds) {
    if (!Number.isFinite(seconds)) return '—';
    const s = Math.max(0, Math.round(seconds));
    if (s < 60) return s + ' s';
    if (s < 3600) return Math.floor(s / 60) + ' min ' + (s % 60) + ' s';
    return Math.floor(s / 3600) + ' h ' + Math.floor((s % 3600) / 60) + ' min';
  }

  function short(id) {
    return String(id).slice(0, 8);
  }

  function table(caption, headers, rows, attrs) {
    return h('div', { class: 'scroll', role: 'region', 'aria-label': caption, tabindex: 0 },
      h('table', attrs || {},
        h('caption', { text: caption }),
        h('thead', {}, h('tr', {}, headers.map((x) => h('th', { scope: 'col' }, x)))),
        h('tbody', {}, rows)));
  }

  function dl(pairs) {
    return h('dl', { class: 'facts' }, pairs.map(([k, v]) => [h('dt', { text: k }), h('dd', {}, v)]));
  }

  function badge(state) {
    return h('span', { class: 'badge state-' + state, text: state });
  }

  function setTitle(t) {
    document.title = t + ' · opesel';
  }

  function show(...children) {
    main.replaceChildren(...children.flat().filter(Boolean));
  }

  // ---- the API ------------------------------------------------------------------------

  class HttpError extends Error {
    constructor(status, message) {
      super(message);
      this.status = status;
    }
  }

  function token() {
    return sessionStorage.getItem(TOKEN_KEY);
  }

  async function api(path, method) {
    const resp = await fetch(path, {
      method: method || 'GET',
      headers: { Authorization: 'Bearer ' + token(), Accept: 'application/json' },
      cache: 'no-store',
      credentials: 'omit',
    });
    if (resp.ok) return resp.json();
    let message = resp.status + ' ' + resp.statusText;
    try {
      const body = await resp.json();
      if (body && body.error && body.error.message) message = body.error.message;
    } catch (_) {
      // Not JSON: keep the status line.
    }
    throw new HttpError(resp.status, message);
  }

  // ---- polling: one loop per page, never faster than once a second ---------------------

  let pollGeneration = 0;
  function poll(step, periodMs) {
    const generation = ++pollGeneration;
    const period = Math.max(1000, periodMs || 1000);
    async function tick() {
      if (generation !== pollGeneration) return;
      let again = true;
      if (!document.hidden) {
        try {
          again = await step();
        } catch (e) {
          again = handle(e);
        }
      }
      if (again !== false && generation === pollGeneration) setTimeout(tick, period);
    }
    setTimeout(tick, period);
  }

  /** Shows what an error means; returns whether polling may go on. */
  function handle(e) {
    if (e instanceof HttpError && e.status === 401) {
      sessionStorage.removeItem(TOKEN_KEY);
      signIn('The coordinator no longer accepts this token. Sign in again.');
      return false;
    }
    if (e instanceof HttpError && (e.status === 404 || e.status === 400)) {
      notFound(e.message);
      return false;
    }
    const box = document.getElementById('problem');
    const text = 'Cannot reach the coordinator: ' + (e && e.message ? e.message : e);
    if (box) {
      box.textContent = text;
      box.hidden = false;
    } else {
      show(h('h1', { text: 'Something went wrong' }), h('p', { role: 'alert', text }));
    }
    return true;
  }

  function problemBox() {
    return h('p', { id: 'problem', class: 'problem', role: 'alert', hidden: true });
  }

  function clearProblem() {
    const box = document.getElementById('problem');
    if (box) box.hidden = true;
  }

  // ---- sign-in -------------------------------------------------------------------------

  function signIn(error) {
    pollGeneration++;
    nav.hidden = true;
    setTitle('Sign in');
    const input = h('input', {
      id: 'token', name: 'token', type: 'password', autocomplete: 'off', required: true,
      spellcheck: 'false', 'aria-describedby': 'token-help' + (error ? ' sign-in-error' : ''),
    });
    const form = h('form', { id: 'sign-in', class: 'card', novalidate: true },
      h('h1', { text: 'Sign in' }),
      h('p', { id: 'token-help', text: 'Paste the coordinator\u2019s bearer token. It is kept for this tab only.' }),
      error ? h('p', { id: 'sign-in-error', class: 'problem', role: 'alert', text: error }) : null,
      h('label', { for: 'token', text: 'Access token' }),
      input,
      h('button', { type: 'submit', text: 'Sign in' }));
    form.addEventListener('submit', async (ev) => {
      ev.preventDefault();
      const t = input.value.trim();
      if (!t) {
        signIn('Enter a token.');
        return;
      }
      sessionStorage.setItem(TOKEN_KEY, t);
      try {
        await api('/v1/studies?limit=1');
      } catch (e) {
        sessionStorage.removeItem(TOKEN_KEY);
        signIn(e instanceof HttpError && e.status === 401
          ? 'The coordinator rejected this token.'
          : 'Cannot reach the coordinator: ' + e.message);
        return;
      }
      route();
    });
    show(form);
    input.focus();
  }

  // ---- not found -----------------------------------------------------------------------

  function notFound(detail) {
    pollGeneration++;
    setTitle('Not found');
    show(h('section', { id: 'not-found', class: 'card' },
      h('h1', { text: 'Not found' }),
      h('p', { text: detail || 'There is no such page.' }),
      h('p', {}, h('a', { href: '/', text: 'Back to the studies' }))));
    main.focus();
  }

  // ---- studies list --------------------------------------------------------------------

  function progressCell(done, total) {
    if (total === null || total === undefined) return '—';
    return h('span', { class: 'progress-cell' },
      h('progress', { max: Math.max(total, 1), value: done || 0, 'aria-label': done + ' of ' + total + ' jobs done' }),
      ' ', done + ' / ' + total);
  }

  async function studiesPage() {
    setTitle('Studies');
    const params = new URLSearchParams(location.search);
    const page = Math.max(1, parseInt(params.get('page') || '1', 10) || 1);
    // `?per=N` (1 to 100) sets the page size; links keep it.
    const per = Math.min(100, Math.max(1, parseInt(params.get('per') || String(PAGE_SIZE), 10) || PAGE_SIZE));
    const perQuery = per === PAGE_SIZE ? '' : '&per=' + per;
    const body = h('div', {});
    show(h('h1', { text: 'Studies' }), problemBox(), body);
    async function load() {
      const list = await api('/v1/studies?limit=' + per + '&offset=' + (page - 1) * per);
      clearProblem();
      const total = list.total === null || list.total === undefined ? list.studies.length : list.total;
      const pages = Math.max(1, Math.ceil(total / per));
      const rows = list.studies.map((st) => h('tr', {},
        h('td', {}, h('a', { href: '/studies/' + st.id }, st.name || short(st.id)),
          h('div', { class: 'sub', text: short(st.id) })),
        h('td', {}, badge(st.state)),
        h('td', { class: 'n', text: int(st.candidates) }),
        h('td', {}, progressCell(st.jobs_completed, st.jobs_total)),
        h('td', {}, st.chosen ? st.chosen.name + ' (#' + st.chosen.candidate + ')' : '—'),
        h('td', { text: time(st.created_at) })));
      const content = [];
      if (total === 0) {
        content.push(h('p', { text: 'No studies yet. Submit one with `opesel study submit`.' }));
      } else {
        content.push(table('Studies, newest first (page ' + page + ' of ' + pages + ', ' + total + ' in all)',
          ['Study', 'State', 'Candidates', 'Progress', 'Chosen policy', 'Created'], rows, { id: 'studies' }));
      }
      const pager = h('nav', { class: 'pager', 'aria-label': 'Pages' });
      if (page > 1) pager.append(h('a', { href: '/?page=' + (page - 1) + perQuery, rel: 'prev', text: '\u2190 Newer' }));
      if (page < pages) pager.append(h('a', { href: '/?page=' + (page + 1) + perQuery, rel: 'next', text: 'Older \u2192' }));
      content.push(pager);
      body.replaceChildren(...content);
      return list.studies.some((st) => st.state === 'running');
    }
    if (await load()) poll(load, 2000);
  }

  // ---- one study -----------------------------------------------------------------------

  const STAGE_NAMES = {
    train: 'Training candidates', aux: 'Auxiliary models', stage1: 'Stage 1',
    stage2: 'Stage 2', extra: 'Extra estimators', truth: 'Ground truth',
  };

  /**
   * Time left of each stage, from the rate at which the page has seen its jobs finish since it
   * first saw the stage under way (a job done or running): the jobs left divided by that rate.
   * `now` (Unix ms) is the clock, so the browser test can check the text against known figures.
   * A stage with nothing done or running yet is `waiting`; one under way whose rate is not
   * known yet (first sighting, or nothing finished since) is `—`; a finished one is `done`.
   */
  class Eta {
    constructor() {
      this.first = {};
    }
    of(stage, done, running, total, now) {
      const t = now === undefined ? Date.now() : now;
      if (done >= total) return 'done';
      const f = this.first[stage];
      if (!f) {
        if (!(done > 0 || running > 0)) return 'waiting';
        this.first[stage] = { t, done };
        return '—';
      }
      const rate = (done - f.done) / ((t - f.t) / 1000);
      if (!(rate > 0)) return '—';
      return duration((total - done) / rate);
    }
  }

  // The pure parts of the page that the browser test checks against known figures; they read
  // nothing but their arguments.
  window.OpeselDashboard = Object.freeze({ Eta, duration });

  function progressTable(status, eta) {
    const rows = status.stages.map((p) => {
      const by = p.by_state || {};
      const done = (by.completed || 0);
      const failed = (by.retryable || 0) + (by.dead || 0);
      return h('tr', { 'data-stage': p.stage },
        h('th', { scope: 'row', text: STAGE_NAMES[p.stage] || p.stage }),
        h('td', {}, progressCell(done, p.total)),
        h('td', { class: 'n', text: by.running || 0 }),
        h('td', { class: 'n', text: failed }),
        h('td', { class: 'eta', text: status.state === 'running' ? eta.of(p.stage, done + (by.cancelled || 0), by.running || 0, p.total) : '—' }));
    });
    return table('Progress by stage', ['Stage', 'Jobs done', 'Running', 'Failed', 'ETA'], rows, { id: 'progress' });
  }

  function hyper(c) {
    const x = c.hyperparameters;
    if (!x) return 'uploaded policy';
    if (x.layers > 0) return x.layers + ' \u00d7 ' + x.units + ', lr ' + x.learning_rate + ', iter ' + x.iteration;
    return 'tabular, iter ' + x.iteration;
  }

  function interval(c, est) {
    // Intervals are drawn when the report carries them
    // (`uncertainty: {estimator: {level, lower, upper, ...}}`).
    const iv = c.uncertainty && c.uncertainty[est];
    if (!iv || !Number.isFinite(iv.lower) || !Number.isFinite(iv.upper)) return null;
    const level = Number.isFinite(iv.level) ? Math.round(100 * iv.level) + ' % ' : '';
    const cell = h('div', { class: 'sub interval', text: level + '[' + num(iv.lower) + ', ' + num(iv.upper) + ']' });
    // FQE refitted on bootstrap resamples (`fqe_refit`): the interval with the fit's spread.
    const r = est === 'fqe' ? c.fqe_refit : null;
    if (!r || !Number.isFinite(r.lower) || !Number.isFinite(r.upper)) return cell;
    return h('div', {}, cell,
      h('div', { class: 'sub interval refit', text: 'refits [' + num(r.lower) + ', ' + num(r.upper) + ']' }));
  }

  function rankingTable(report, spec, sortState, rerender) {
    const s1 = spec.selection.stage1;
    const s2 = spec.selection.stage2;
    const cols = [
      { key: 'candidate', label: 'Candidate', value: (c) => c.candidate, asc: true },
      { key: 'name', label: 'Name', value: (c) => c.name, asc: true },
      { key: 'hyper', label: 'Hyperparameters', value: hyper, asc: true },
      { key: 'stage1', label: 'Stage 1 (' + s1 + ')', value: (c) => c.scores[s1] },
      { key: 'stage2', label: 'Stage 2 (' + s2 + ')', value: (c) => c.scores[s2] },
      { key: 'kept', label: 'Kept', value: (c) => (c.kept === null || c.kept === undefined ? null : (c.kept ? 1 : 0)) },
      { key: 'true_value', label: 'True value', value: (c) => c.true_value },
      { key: 'true_rank', label: 'True rank', value: (c) => c.true_rank, asc: true },
    ];
    const col = cols.find((c) => c.key === sortState.key) || cols[4];
    const dir = sortState.dir || (col.asc ? 'ascending' : 'descending');
    const sorted = report.candidates.slice().sort((a, b) => {
      const va = col.value(a);
      const vb = col.value(b);
      const missing = (v) => v === null || v === undefined || (typeof v === 'number' && !Number.isFinite(v));
      if (missing(va) && missing(vb)) return a.candidate - b.candidate;
      if (missing(va)) return 1;
      if (missing(vb)) return -1;
      const cmp = typeof va === 'number' ? va - vb : String(va).localeCompare(String(vb));
      return (dir === 'ascending' ? cmp : -cmp) || a.candidate - b.candidate;
    });
    const chosen = report.chosen ? report.chosen.candidate : null;
    const headers = cols.map((c) => {
      const active = c.key === col.key;
      const th = h('th', { scope: 'col', 'aria-sort': active ? dir : 'none' },
        h('button', {
          type: 'button', class: 'sort', 'data-key': c.key,
          onclick: () => {
            const next = active ? (dir === 'ascending' ? 'descending' : 'ascending') : (c.asc ? 'ascending' : 'descending');
            sortState.key = c.key;
            sortState.dir = next;
            rerender();
            const again = document.querySelector('#ranking button[data-key="' + c.key + '"]');
            if (again) again.focus();
          },
        }, c.label, h('span', { 'aria-hidden': 'true', text: active ? (dir === 'ascending' ? ' \u25b2' : ' \u25bc') : '' })));
      return th;
    });
    const rows = sorted.map((c) => h('tr', { class: c.candidate === chosen ? 'chosen' : null, 'data-candidate': c.candidate },
      h('td', { class: 'n' }, c.candidate, c.candidate === chosen ? h('span', { class: 'tag', text: 'chosen' }) : null),
      h('td', { text: c.name }),
      h('td', { text: hyper(c) }),
      h('td', { class: 'n' }, num(c.scores[s1]), interval(c, s1)),
      h('td', { class: 'n' }, num(c.scores[s2]), interval(c, s2)),
      h('td', { text: c.kept === null || c.kept === undefined ? '—' : (c.kept ? 'yes' : 'no') }),
      h('td', { class: 'n', text: num(c.true_value) }),
      h('td', { class: 'n', text: c.true_rank === null || c.true_rank === undefined ? '—' : c.true_rank })));
    return h('div', { class: 'scroll', role: 'region', 'aria-label': 'Ranking', tabindex: 0 },
      h('table', { id: 'ranking' },
        h('caption', { text: 'Candidates (sort by any column; the chosen policy is marked)' }),
        h('thead', {}, h('tr', {}, headers)),
        h('tbody', {}, rows)));
  }

  function gateSection(gate, report) {
    if (!gate) return h('p', { text: 'The gate decides once stage 1 is complete.' });
    const byIdx = report.candidates;
    const name = (i) => (byIdx[i] ? byIdx[i].name : '#' + i);
    const lowestKept = gate.kept.length ? gate.scores[gate.kept[gate.kept.length - 1]] : null;
    const bestPruned = gate.pruned.length ? gate.scores[gate.pruned[0]] : null;
    return h('div', { id: 'gate' },
      h('p', {},
        'Stage 1 (' + gate.stage1 + ') scored all ' + gate.scores.length + ' candidates; the ' + gate.alpha +
        ' best went on to stage 2 and ' + gate.pruned.length + ' were pruned (decided ' + time(gate.decided_at) + '). ' +
        'Kept candidates scored at least ' + num(lowestKept) +
        (bestPruned === null ? '.' : '; the best pruned one scored ' + num(bestPruned) + '.')),
      table('Kept by the gate, best first', ['Candidate', 'Name', 'Stage-1 score'],
        gate.kept.map((i) => h('tr', {}, h('td', { class: 'n', text: i }), h('td', { text: name(i) }),
          h('td', { class: 'n', text: num(gate.scores[i]) }))), { id: 'kept' }));
  }

  function computeSection(c) {
    const kinds = Object.entries(c.cpu_seconds_by_kind || {});
    return h('div', { id: 'compute' },
      dl([
        ['CPU-seconds spent', h('span', { id: 'spent', text: num(c.cpu_seconds_total, 1) + ' CPU-s' })],
        ['of which stage 2', num(c.stage2_cpu_seconds, 1) + ' on ' + c.stage2_candidates + ' candidates'],
        ['Stage 2 on every candidate (estimated)', num(c.stage2_all_k_estimated_cpu_seconds, 1)],
        ['Saved by the gate (estimated)', h('strong', { id: 'saved', text: num(c.estimated_cpu_seconds_saved, 1) + ' CPU-s' })],
        ['Stage-2 jobs avoided', int(c.stage2_jobs_avoided)],
        ['Failed attempts', num(c.cpu_seconds_failed_attempts, 1) + ' CPU-s'],
      ]),
      kinds.length ? table('CPU-seconds by job kind', ['Kind', 'CPU-seconds'],
        kinds.map(([k, v]) => h('tr', {}, h('td', { text: k }), h('td', { class: 'n', text: num(v, 2) })))) : null);
  }

  function estimatorsSection(report) {
    if (!report.estimators.length) return null;
    return table('Ranking quality of each estimator (against the true values)',
      ['Estimator', 'Scored', 'Spearman \u03c1', 'Regret', 'Regret@5', 'Regret@10'],
      report.estimators.map((m) => h('tr', {},
        h('td', { text: m.estimator }), h('td', { class: 'n', text: m.scored }),
        h('td', { class: 'n', text: num(m.spearman, 3) }), h('td', { class: 'n', text: num(m.regret) }),
        h('td', { class: 'n', text: num(m.regret_at['5']) }), h('td', { class: 'n', text: num(m.regret_at['10']) }))),
      { id: 'estimators' });
  }

  function inlineSvg(markup, label) {
    const doc = new DOMParser().parseFromString(markup, 'image/svg+xml');
    const root = doc.documentElement;
    if (!root || root.nodeName !== 'svg') return h('p', { text: 'This figure could not be read.' });
    const svg = document.importNode(root, true);
    svg.setAttribute('role', 'img');
    svg.setAttribute('aria-label', label);
    return svg;
  }

  function figuresSection(figs) {
    if (!figs) return h('p', { text: 'Loading figures\u2026' });
    if (!figs.figures.length) return h('p', { text: 'The figures need ground truth and completed stage-2 jobs.' });
    return h('div', { id: 'figures' }, figs.figures.map((f) => {
      const box = h('div', { class: 'figure' });
      const details = h('details', { 'data-figure': f.name },
        h('summary', { text: f.title }), box);
      details.addEventListener('toggle', () => {
        if (details.open && !box.firstChild) box.append(inlineSvg(f.svg, f.title));
      });
      return details;
    }));
  }

  function cancelDialog(status, onCancelled) {
    const dialog = h('dialog', { id: 'cancel-dialog', 'aria-labelledby': 'cancel-title' });
    const error = h('p', { class: 'problem', role: 'alert', hidden: true });
    const confirm = h('button', { type: 'button', class: 'danger', id: 'confirm-cancel', text: 'Cancel the study' });
    const keep = h('button', { type: 'button', id: 'keep-running', text: 'Keep it running' });
    append(dialog, [
      h('h2', { id: 'cancel-title', text: 'Cancel this study?' }),
      h('p', { text: 'Its unfinished jobs (' + (status.name || short(status.id)) + ') will be cancelled. This cannot be undone.' }),
      error,
      h('div', { class: 'actions' }, keep, confirm),
    ]);
    keep.addEventListener('click', () => dialog.close());
    confirm.addEventListener('click', async () => {
      confirm.disabled = true;
      try {
        const st = await api('/v1/studies/' + status.id + '/cancel', 'POST');
        dialog.close();
        onCancelled(st);
      } catch (e) {
        confirm.disabled = false;
        error.textContent = 'Cancelling failed: ' + e.message;
        error.hidden = false;
      }
    });
    return dialog;
  }

  async function studyPage(id) {
    setTitle('Study');
    const status0 = await api('/v1/studies/' + encodeURIComponent(id));
    const eta = new Eta();
    const sortState = { key: 'stage2', dir: null };
    const state = { status: status0, report: null, figures: null, completed: -1 };

    const head = h('div', {});
    const live = h('p', { id: 'live', class: 'sub', 'aria-live': 'polite' });
    const progress = h('section', { 'aria-labelledby': 'h-progress' });
    const gate = h('section', { 'aria-labelledby': 'h-gate' });
    const ranking = h('section', { 'aria-labelledby': 'h-ranking' });
    const quality = h('div', {});
    const figures = h('section', { 'aria-labelledby': 'h-figures' });
    const compute = h('section', { 'aria-labelledby': 'h-compute' });
    show(head, problemBox(), live, progress, gate, ranking, figures, compute);

    function drawHead() {
      const st = state.status;
      setTitle(st.name || 'Study ' + short(st.id));
      const spec = st.spec;
      const cancel = st.state === 'running'
        ? h('button', { type: 'button', class: 'danger', id: 'cancel', text: 'Cancel study\u2026' })
        : null;
      const children = [
        h('h1', {}, st.name || 'Study ' + short(st.id), ' ', badge(st.state)),
        dl([
          ['Study', h('code', { text: st.id })],
          ['Candidates', int(st.candidates)],
          ['Selection', spec.selection.stage1 + ' \u2192 ' + spec.selection.stage2 + ', \u03b1 = ' + spec.selection.alpha],
          ['Approximator', spec.approximator],
          ['Datasets', h('span', {},
            h('a', { href: '/datasets/' + spec.training_dataset, text: 'training ' + short(spec.training_dataset) }), ', ',
            h('a', { href: '/datasets/' + spec.validation_dataset, text: 'validation ' + short(spec.validation_dataset) }))],
          ['Created', time(st.created_at)],
          ['Finished', time(st.finished_at)],
          ['Chosen policy', st.chosen ? st.chosen.name + ' (#' + st.chosen.candidate + ', stage-2 score ' + num(st.chosen.stage2_score) + ')' : '—'],
        ]),
        st.error ? h('p', { class: 'problem', role: 'alert', text: 'Failed: ' + st.error }) : null,
        cancel,
      ];
      head.replaceChildren(...children.filter(Boolean));
      if (cancel) {
        const dialog = cancelDialog(st, (after) => {
          state.status = after;
          drawStatus();
        });
        head.append(dialog);
        cancel.addEventListener('click', () => dialog.showModal());
      }
    }

    let headKey = null;
    /** The head holds the cancel dialog: it is redrawn only when the study's state changes. */
    function drawStatus() {
      const st = state.status;
      const key = JSON.stringify([st.state, st.finished_at, st.error, st.chosen]);
      if (key !== headKey) {
        headKey = key;
        drawHead();
      }
      const by = st.jobs_by_state || {};
      const total = Object.values(by).reduce((a, b) => a + b, 0);
      live.textContent = (by.completed || 0) + ' of ' + total + ' jobs done' +
        (st.state === 'running' ? ', ' + (by.running || 0) + ' running' : '') + '.';
      progress.replaceChildren(h('h2', { id: 'h-progress', text: 'Progress' }), progressTable(st, eta));
    }

    /** Redrawn only when a new report arrived, so keyboard focus and open figures stay put. */
    function drawReport() {
      const st = state.status;
      const report = state.report;
      if (!report) return;
      gate.replaceChildren(h('h2', { id: 'h-gate', text: 'Gate decision' }), gateSection(report.gate, report));
      const redraw = () => {
        ranking.replaceChildren(h('h2', { id: 'h-ranking', text: 'Ranking' }),
          rankingTable(report, st.spec, sortState, redraw), quality);
      };
      quality.replaceChildren(...[estimatorsSection(report),
        report.chosen_regret === null || report.chosen_regret === undefined ? null
          : h('p', { id: 'regret', text: 'Regret of the chosen policy: ' + num(report.chosen_regret) })].filter(Boolean));
      redraw();
      compute.replaceChildren(h('h2', { id: 'h-compute', text: 'Compute' }), computeSection(report.compute));
    }

    function drawFigures() {
      figures.replaceChildren(h('h2', { id: 'h-figures', text: 'Figures' }), figuresSection(state.figures));
    }

    /** One poll: `fresh` is a status just read (the page's first), so no second request. */
    async function refresh(fresh) {
      const st = fresh || await api('/v1/studies/' + encodeURIComponent(id));
      clearProblem();
      state.status = st;
      const completed = (st.jobs_by_state || {}).completed || 0;
      // The report and figures are heavier: fetch them only when a job finished.
      if (completed !== state.completed || !state.report) {
        state.completed = completed;
        state.report = await api('/v1/studies/' + encodeURIComponent(id) + '/report');
        drawReport();
        if (st.state !== 'running' || !state.figures) {
          state.figures = await api('/v1/studies/' + encodeURIComponent(id) + '/figures');
          drawFigures();
        }
      }
      drawStatus();
      return st.state === 'running';
    }

    drawStatus();
    drawFigures();
    if (await refresh(status0)) poll(() => refresh(null), 1000);
  }

  // ---- a dataset -----------------------------------------------------------------------

  function barChart(label, bars, xLabel) {
    // bars: [{label, value}]; drawn with attributes only (the policy allows no inline style).
    const W = 640;
    const H = 220;
    const L = 56;
    const B = 40;
    const max = Math.max(1, ...bars.map((b) => b.value));
    const bw = (W - L - 10) / Math.max(1, bars.length);
    const svg = s('svg', { viewBox: '0 0 ' + W + ' ' + H, class: 'chart', role: 'img', 'aria-label': label });
    svg.append(s('title', {}, label));
    svg.append(s('line', { x1: L, y1: H - B, x2: W - 5, y2: H - B, stroke: '#444' }));
    svg.append(s('text', { x: L - 6, y: 14, 'text-anchor': 'end', 'font-size': 11 }, int(max)));
    svg.append(s('text', { x: L - 6, y: H - B, 'text-anchor': 'end', 'font-size': 11 }, '0'));
    svg.append(s('text', { x: (L + W) / 2, y: H - 4, 'text-anchor': 'middle', 'font-size': 12 }, xLabel));
    const every = Math.ceil(bars.length / 12);
    bars.forEach((b, i) => {
      const hgt = ((H - B - 10) * b.value) / max;
      const x = L + i * bw;
      svg.append(s('rect', { x: x + 1, y: H - B - hgt, width: Math.max(1, bw - 2), height: hgt, fill: '#1f77b4', class: 'bar' },
        s('title', {}, b.label + ': ' + int(b.value))));
      if (i % every === 0) {
        svg.append(s('text', { x: x + bw / 2, y: H - B + 14, 'text-anchor': 'middle', 'font-size': 10 }, b.label));
      }
    });
    return h('figure', { class: 'chart-box' }, svg, h('figcaption', { text: label }));
  }

  function rewardTable(caption, r, id) {
    return table(caption, ['Count', 'Mean', 'Min', 'Max', 'Positive', 'Negative'],
      [h('tr', {}, h('td', { class: 'n', text: int(r.count) }), h('td', { class: 'n', text: num(r.mean) }),
        h('td', { class: 'n', text: num(r.min) }), h('td', { class: 'n', text: num(r.max) }),
        h('td', { class: 'n', text: int(r.positive) }), h('td', { class: 'n', text: int(r.negative) }))], { id });
  }

  function behaviour(b) {
    if (!b || !b.type) return String(b);
    if (b.epsilon !== undefined) return b.type.replace(/_/g, '-') + ' \u03b5 = ' + b.epsilon;
    if (b.action !== undefined) return b.type + ' action ' + b.action;
    return b.type;
  }

  async function datasetPage(id) {
    setTitle('Dataset');
    const info = await api('/v1/datasets/' + encodeURIComponent(id));
    const stats = await api('/v1/datasets/' + encodeURIComponent(id) + '/stats');
    setTitle('Dataset ' + short(info.id));
    const o = info.origin || {};
    const origin = o.type === 'simulated' && o.request
      ? 'simulated (' + behaviour(o.request.behavior) + ' behaviour, seed ' + o.request.seed + ', ' + o.request.convention + ' convention)'
      : o.type || '—';
    const lengths = stats.length_histogram.map((b) => ({ label: b.lo === b.hi ? String(b.lo) : b.lo + '\u2013' + b.hi, value: b.count }));
    const actions = stats.action_counts.map((n, a) => ({ label: String(a), value: n }));
    const actionTotal = stats.action_counts.reduce((a, b) => a + b, 0) || 1;
    show(
      h('h1', {}, 'Dataset ', h('code', { text: short(info.id) })),
      dl([
        ['Id', h('code', { text: info.id })],
        ['Episodes', h('span', { id: 'episodes', text: int(stats.episodes) })],
        ['Steps', h('span', { id: 'steps', text: int(stats.steps) })],
        ['Terminated episodes', int(stats.terminated)],
        ['Episode length', stats.min_length + ' to ' + stats.max_length + ' steps, mean ' + num(stats.mean_length, 2)],
        ['Actions', int(info.n_actions)],
        ['States', info.n_states === null ? '—' : int(info.n_states)],
        ['Discount \u03b3', info.gamma],
        ['Origin', origin],
        ['Size', int(info.bytes) + ' bytes'],
        ['Stored', time(info.created_at)],
      ]),
      h('section', { 'aria-labelledby': 'h-lengths' }, h('h2', { id: 'h-lengths', text: 'Episode lengths' }),
        barChart('Episodes by length (steps)', lengths, 'episode length (steps)'),
        table('Episode length histogram', ['Length', 'Episodes'],
          stats.length_histogram.map((b) => h('tr', {}, h('td', { text: b.lo === b.hi ? b.lo : b.lo + '\u2013' + b.hi }),
            h('td', { class: 'n', text: int(b.count) }))), { id: 'lengths', class: 'compact' })),
      h('section', { 'aria-labelledby': 'h-actions' }, h('h2', { id: 'h-actions', text: 'Action frequencies' }),
        barChart('Steps by action taken', actions, 'action'),
        table('Action frequencies', ['Action', 'Steps', 'Share'],
          stats.action_counts.map((n, a) => h('tr', {}, h('td', { class: 'n', text: a }), h('td', { class: 'n', text: int(n) }),
            h('td', { class: 'n', text: num((100 * n) / actionTotal, 1) + ' %' }))), { id: 'actions', class: 'compact' })),
      h('section', { 'aria-labelledby': 'h-rewards' }, h('h2', { id: 'h-rewards', text: 'Rewards' }),
        rewardTable('Per-step reward', stats.step_reward, 'step-reward'),
        rewardTable('Episode return (undiscounted)', stats.episode_return, 'episode-return')));
  }

  // ---- workers -------------------------------------------------------------------------

  async function workersPage() {
    setTitle('Workers');
    const body = h('div', {});
    show(h('h1', { text: 'Workers' }), problemBox(), body);
    async function load() {
      const list = await api('/v1/workers');
      clearProblem();
      if (!list.workers.length) {
        body.replaceChildren(h('p', { text: 'No worker was seen in the last hour.' }));
        return true;
      }
      const rows = list.workers.map((w) => h('tr', { 'data-worker': w.worker_id },
        h('th', { scope: 'row', text: w.worker_id }),
        h('td', {}, w.running.length
          ? h('ul', { class: 'plain' }, w.running.map((j) => h('li', {},
            j.kind, j.candidate === null || j.candidate === undefined ? '' : ' #' + j.candidate, ' (job ' + j.job_id + ', attempt ' + j.attempt + ')',
            j.study_id ? [' of ', h('a', { href: '/studies/' + j.study_id, text: short(j.study_id) })] : null)))
          : 'idle'),
        h('td', { class: 'n', text: num(w.cpu_seconds, 3) }),
        h('td', { class: 'n', text: w.attempts_completed + ' / ' + w.attempts_failed }),
        h('td', { text: w.last_heartbeat_at === null || w.last_heartbeat_at === undefined ? '—' : ago(w.last_heartbeat_at) }),
        h('td', { text: ago(w.last_seen_at) })));
      body.replaceChildren(table('Workers seen since ' + time(list.since) + ', most recent first',
        ['Worker', 'Running', 'CPU-seconds', 'Attempts done / failed', 'Last heartbeat', 'Last seen'], rows, { id: 'workers' }));
      return true;
    }
    await load();
    poll(load, 2000);
  }

  // ---- routing -------------------------------------------------------------------------

  async function route() {
    pollGeneration++;
    if (!token()) {
      signIn(null);
      return;
    }
    nav.hidden = false;
    const path = location.pathname.replace(/\/+$/, '') || '/';
    let m;
    try {
      if (path === '/') await studiesPage();
      else if ((m = path.match(/^\/studies\/([^/]+)$/))) await studyPage(decodeURIComponent(m[1]));
      else if ((m = path.match(/^\/datasets\/([^/]+)$/))) await datasetPage(decodeURIComponent(m[1]));
      else if (path === '/workers') await workersPage();
      else notFound('There is no page at ' + path + '.');
    } catch (e) {
      handle(e);
    }
  }

  document.getElementById('sign-out').addEventListener('click', () => {
    sessionStorage.removeItem(TOKEN_KEY);
    signIn(null);
  });
  route();
})();
