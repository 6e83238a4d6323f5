// conveyorctl scope: the page. One WebSocket (/ws) brings hello, data, status and answer
// messages; controls go back on it as JSON. Charts are uPlot, redrawn at display rate
// (requestAnimationFrame, at most ~30 per second) from the points of the last `window` s.
(function () {
  'use strict';
  const $ = (id) => document.getElementById(id);
  const SIGNALS = ['x_m', 'setpoint', 'theta', 'voltage_cmd', 'voltage_applied', 'current'];
  const state = {
    ws: null, you: null, hello: null, connected: false, frames: 0, points: 0,
    window: 10, tmax: null, dirty: false, lastDraw: 0, answers: [], status: null,
    data: { t: [] },
  };
  SIGNALS.forEach((s) => { state.data[s] = []; });
  window.scope = state; // for a look from the browser console (and the browser test)

  // ---------------------------------------------------------------- charts
  const charts = {};
  const CHART_HEIGHT = 160;
  // The least span of each plot's y axis, centred on the signal when it moves less: a settled
  // signal (constant, or noise in its last digits) is drawn flat in the middle, not stretched
  // over the full height. The current plot shows torque [N m] when the node's K_m is unknown.
  const MIN_SPAN = {
    load: 0.001, // m: 1 mm of x_m (and the setpoint)
    angle: 0.01, // rad of motor theta (1 mm of belt at the rig's 0.1 m pulley radius)
    voltage: 0.1, // V, commanded and applied
    current: 0.01, // A of armature current
    torque: 0.01, // N m of motor torque (0.005 A at the rig's K_m of 2 N m/A)
  };
  const Y_AXIS_MIN = 50; // px: the y axes' least width (ticks, gap and labels)
  const yAxisWidth = {}; // px each plot's y labels need now: all plots take the widest

  function yRange(span) {
    return (u, lo, hi) => {
      if (lo == null || hi == null || !Number.isFinite(lo) || !Number.isFinite(hi)) {
        return [-span / 2, span / 2];
      }
      if (hi - lo < span) {
        const mid = (lo + hi) / 2;
        return [mid - span / 2, mid + span / 2];
      }
      return uPlot.rangeNum(lo, hi, 0.1, true); // uPlot's own: 10 % padding, round ends
    };
  }
  // Tick labels with as many decimals as the tick step has (0.0002 m: four), so two ticks
  // never read alike; the ticks are multiples of the step, so the step's digits are enough.
  function decimals(step) {
    let d = 0;
    while (d < 12 && Math.abs(step * 10 ** d - Math.round(step * 10 ** d)) > 1e-6 * step * 10 ** d) d++;
    return d;
  }
  function tickLabels(u, splits, axisIdx, space, step) {
    const d = decimals(step);
    return splits.map((v) => (Math.abs(v) < step / 2 ? 0 : v).toFixed(d)); // no "-0.000"
  }
  function ySize(name) { // as wide as the widest plot's labels need (uPlot's axis-autosize)
    return (u, values, axisIdx, cycle) => {
      const axis = u.axes[axisIdx];
      if (cycle > 1) return axis._size; // uPlot asks again while labels change: settle
      let width = 0;
      if (values) {
        u.ctx.font = axis.font[0];
        values.forEach((v) => { width = Math.max(width, u.ctx.measureText(v).width); });
      }
      yAxisWidth[name] = Math.ceil(width / devicePixelRatio) + axis.ticks.size + axis.gap + 2;
      return Math.max(Y_AXIS_MIN, ...Object.values(yAxisWidth));
    };
  }
  function chartWidth() { return Math.max(300, $('charts').clientWidth - 2); }
  function makeCharts(hello) {
    const colour = hello.colours, label = hello.labels;
    const current = hello.current; // 'current' (A) or 'torque' (N m) when K_m is unknown
    const specs = {
      load: { el: 'chart-load', y: label.x_m, series: [
        { key: 'x_m', label: 'load x_m', stroke: colour.x_m },
        { key: 'setpoint', label: 'setpoint', stroke: colour.setpoint, dash: [6, 4] }] },
      angle: { el: 'chart-angle', y: label.theta, series: [
        { key: 'theta', label: 'motor theta', stroke: colour.theta }] },
      voltage: { el: 'chart-voltage', y: label.voltage, series: [
        { key: 'voltage_applied', label: 'applied', stroke: colour.voltage_applied },
        { key: 'voltage_cmd', label: 'commanded', stroke: colour.voltage_cmd, dash: [6, 4] }] },
      current: { el: 'chart-current', y: label[current], series: [
        { key: 'current', label: current === 'current' ? 'armature current' : 'motor torque',
          stroke: colour[current] }] },
    };
    Object.entries(specs).forEach(([name, spec]) => {
      const el = $(spec.el);
      el.innerHTML = '';
      const unit = (spec.y.match(/\[.*\]$/) || [''])[0];
      const span = MIN_SPAN[name === 'current' ? current : name];
      const opts = {
        title: spec.y, width: chartWidth(), height: CHART_HEIGHT,
        scales: { x: { time: false, range: () => xRange() }, y: { range: yRange(span) } },
        axes: [{ label: name === 'current' ? 'time [s]' : null, size: name === 'current' ? 45 : 28 },
               { label: unit, size: ySize(name), space: 20, values: tickLabels }],
        series: [{ label: 't [s]', value: (u, v) => v == null ? '--' : v.toFixed(3) }].concat(
          spec.series.map((s) => ({ label: s.label, stroke: s.stroke, width: 1.5,
            dash: s.dash, spanGaps: false,
            value: (u, v) => v == null ? '--' : v.toPrecision(5) }))),
        legend: { live: true },
      };
      charts[name] = { plot: new uPlot(opts, emptyData(spec.series.length), el), keys: spec.series.map((s) => s.key) };
    });
    state.charts = charts;
  }
  function emptyData(n) { const d = [[]]; for (let i = 0; i < n; i++) d.push([]); return d; }
  function xRange() {
    const t = state.tmax == null ? 0 : state.tmax;
    return [t - state.window, t];
  }
  window.addEventListener('resize', () => {
    Object.values(charts).forEach((c) => c.plot.setSize({ width: chartWidth(), height: CHART_HEIGHT }));
  });

  function addData(msg) {
    const d = state.data;
    const n = msg.t.length;
    for (let i = 0; i < n; i++) d.t.push(msg.t[i]);
    SIGNALS.forEach((s) => { const src = msg[s]; for (let i = 0; i < n; i++) d[s].push(src[i]); });
    if (n) state.tmax = d.t[d.t.length - 1];
    const setpoint = n ? msg.setpoint[n - 1] : null;
    if (setpoint != null && !state.setpointEdited) $('setpoint').value = setpoint; // the current one
    // keep one window (plus a little): drop older points in chunks, not one by one
    const keepFrom = state.tmax - state.window - 1;
    let cut = 0;
    while (cut < d.t.length && d.t[cut] < keepFrom) cut++;
    if (cut > 500 || (cut > 0 && cut === d.t.length)) {
      d.t.splice(0, cut);
      SIGNALS.forEach((s) => d[s].splice(0, cut));
    }
    state.frames += 1;
    state.points += n;
    state.dirty = true;
  }
  function clearData() {
    Object.keys(state.data).forEach((k) => { state.data[k] = []; });
    state.tmax = null;
    state.dirty = true;
  }
  function draw(now) {
    if (state.dirty && now - state.lastDraw > 30) {
      state.lastDraw = now;
      state.dirty = false;
      const d = state.data;
      Object.values(charts).forEach((c) => {
        c.plot.setData([d.t].concat(c.keys.map((k) => d[k])));
      });
      // a plot whose y axis is narrower than the widest one's labels: lay it out again, so
      // the time axes of all plots stay one above the other
      const width = Math.max(Y_AXIS_MIN, ...Object.values(yAxisWidth));
      Object.values(charts).forEach((c) => {
        if (c.plot.axes[1]._size !== width) c.plot.redraw(false, true);
      });
      state.draws = (state.draws || 0) + 1;
    }
    requestAnimationFrame(draw);
  }
  requestAnimationFrame(draw);

  // ---------------------------------------------------------------- status
  function fmt(v, digits, unit) { return v == null ? '--' : `${Number(v).toFixed(digits)} ${unit}`; }
  function showStatus(s) {
    state.status = s;
    const health = $('health');
    health.textContent = s.health;
    health.className = 'badge ' + String(s.health).toLowerCase();
    $('message').textContent = s.message || '';
    $('fault').textContent = s.fault ? `fault: ${s.fault}` : '';
    if (s.node) $('node').textContent = s.node;
    $('backend').textContent = [s.backend, s.model].filter(Boolean).join(', ') || '--';
    $('watchdog').textContent = s.watchdog || '--';
    $('paused').textContent = s.paused ? 'yes' : 'no';
    $('lateness').textContent = s.lateness_p99 == null ? '--' : fmt(s.lateness_p99 * 1e3, 3, 'ms');
    $('overruns').textContent = `${s.overruns ?? '--'} / ${s.skipped_periods ?? '--'}`;
    $('age').textContent = s.command_age == null ? '--' : (s.command_age === 'never' ? 'never' : `${s.command_age} s`);
    $('rate').textContent = s.state_rate == null ? '--' : `${Math.round(s.state_rate)} /s`;
    $('pages').textContent = `${s.pages ?? '--'} / ${s.frames_dropped ?? '--'}`; // to slow pages
    const holding = $('holding');
    if (s.holder == null) holding.textContent = 'this page commands nothing';
    else if (s.holder === state.you) holding.textContent = `this page holds ${s.holding.toFixed(2)} V (re-sent 30 times a second)`;
    else holding.textContent = `another page holds ${s.holding.toFixed(2)} V`;
  }
  function showAnswer(a) {
    state.answers.push(a);
    const el = $('answer');
    el.textContent = `${a.name}: ${a.message}`;
    el.className = 'note ' + (a.success ? 'good' : 'bad');
  }
  function applyHello(h) {
    state.hello = h;
    if (h.you != null) { // a new connection: its history follows, on that scope's time axis
      state.you = h.you;
      clearData();
    }
    state.window = h.window;
    $('node').textContent = h.node ? `${h.node} (${h.kind})` : `waiting for a conveyor in ${h.namespace}`;
    const slider = $('voltage');
    slider.min = -h.voltage_limit;
    slider.max = h.voltage_limit;
    const services = new Set(h.services);
    $('recover').disabled = !services.has('recover');
    $('recover').title = services.has('recover') ? '' : 'this node offers no ~/recover (the simulator)';
    $('reset').disabled = !services.has('reset') && h.node != null;
    if (!charts.load || (state.currentKind && state.currentKind !== h.current)) makeCharts(h);
    state.currentKind = h.current;
  }

  // ---------------------------------------------------------------- connection
  function connect() {
    const ws = new WebSocket(`ws://${location.host}/ws`);
    state.ws = ws;
    ws.onopen = () => {
      state.connected = true;
      $('link').textContent = 'live';
      $('link').className = 'badge on';
    };
    ws.onmessage = (event) => {
      const msg = JSON.parse(event.data);
      if (msg.type === 'data') addData(msg);
      else if (msg.type === 'status') showStatus(msg);
      else if (msg.type === 'hello') applyHello(msg);
      else if (msg.type === 'answer') showAnswer(msg);
      else if (msg.type === 'restart') clearData();
    };
    ws.onclose = () => {
      state.connected = false;
      $('link').textContent = 'disconnected: retrying';
      $('link').className = 'badge off';
      setTimeout(connect, 1000);
    };
  }
  function send(msg) {
    if (state.ws && state.ws.readyState === WebSocket.OPEN) state.ws.send(JSON.stringify(msg));
  }

  // ---------------------------------------------------------------- controls
  const slider = $('voltage');
  function setVoltage(v) {
    v = Math.max(Number(slider.min), Math.min(Number(slider.max), v));
    slider.value = v;
    $('voltage-value').textContent = `${Number(v).toFixed(1)} V`;
    send({ type: 'voltage', value: Number(v) });
  }
  slider.addEventListener('input', () => setVoltage(Number(slider.value)));
  document.querySelectorAll('#steps button').forEach((b) => b.addEventListener('click', () => {
    if (b.dataset.set != null) setVoltage(Number(b.dataset.set));
    else setVoltage(Number(slider.value) + Number(b.dataset.step));
  }));
  $('release').addEventListener('click', () => {
    slider.value = 0;
    $('voltage-value').textContent = '0.0 V';
    send({ type: 'release' });
  });
  $('setpoint').addEventListener('input', () => { state.setpointEdited = true; });
  $('send-setpoint').addEventListener('click', () => send({ type: 'setpoint', value: Number($('setpoint').value) }));
  ['pause', 'resume', 'reset', 'recover'].forEach((name) =>
    $(name).addEventListener('click', () => send({ type: 'service', name })));

  connect();
})();
