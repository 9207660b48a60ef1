// The factory view: one card per followed cell, live from each cell's stream.
"use strict";

function renderCard(card, view, linked) {
  const r = view ? view.run : {};
  const banner = view ? daemonBanner(view, linked) : { cls: "waiting", text: "connecting…" };
  const link = `/cell/${encodeURIComponent(card.dataset.cell)}`;
  card.replaceChildren(
    el("h2", {}, el("a", { href: link }, card.dataset.cell)),
    el("div", { class: `banner ${banner.cls}` }, banner.text),
    view ? el("div", {}, `plan v${r.plan_version || "–"} · ${r.done}/${r.total} actions · `
              + `${r.parts_done}/${r.parts_total} parts`
              + (r.cycle_time != null ? ` · cycle ${r.cycle_time.toFixed(2)} s` : "")
              + ` · cost ${(r.cost_so_far ?? 0).toFixed(3)}${r.paused ? " · PAUSED" : ""}`) : "",
    view ? el("progress", { class: "run", max: r.total || 1, value: r.done || 0 }) : "",
    view ? el("div", {}, Object.values(view.agents).map(pillFor)) : "",
    view?.events.length ? el("div", { class: "note last" },
                             `${clock(view.events.at(-1).stamp)} ${eventText(view.events.at(-1))}`) : "",
  );
}

function pillFor(a) {
  const pill = statePill(a.state);
  pill.textContent = `${a.name}: ${a.state}`;
  return pill;
}

fetch("/api/cells").then((r) => r.json()).then(({ cells }) => {
  const box = document.getElementById("cells");
  for (const { name } of cells) {
    const card = el("div", { class: "cellcard", "data-cell": name });
    box.append(card);
    let view = null, linked = false;
    renderCard(card, null, false);
    followCell(name, (v) => { view = v; renderCard(card, view, linked); },
               (ok) => { linked = ok; if (view) renderCard(card, view, linked); });
  }
});

// A factory's orders (with `shopfloor dashboard --factory`): where each went and why, the
// quotes it was given, moves; polled from the coordinator's state.
const FACTORY_EVERY_MS = 1000;

function renderFactory(box, state) {
  const rows = state.orders.slice().reverse().map((o) => {
    const quotes = o.quotes.map((q) => q.able
      ? `${q.cell} ${q.marginal_cost.toFixed(3)} / ${q.completion_s.toFixed(1)} s`
      : `${q.cell}: ${q.reason}`).join("; ");
    const done = o.progress && o.progress.units != null
      ? ` · ${o.progress.achieved}/${o.progress.units} done` : "";
    const moved = o.moved.length ? ` · moved from ${o.moved.map((m) => m.cell).join(", ")}` : "";
    return el("tr", { class: `order ${o.state}`, "data-order": o.id },
      el("td", {}, o.id), el("td", {}, `${o.count} ${o.kind}`),
      el("td", {}, o.cell ? `${o.state} → ${o.cell} (${o.cell_order})${done}${moved}` : o.state),
      el("td", { class: "note" }, o.reason), el("td", { class: "note" }, quotes));
  });
  box.hidden = false;
  box.replaceChildren(
    el("h2", {}, `orders to factory ${state.factory}`),
    el("table", {}, el("tr", {}, ...["order", "what", "where", "why", "quotes"].map(
      (h) => el("th", {}, h))), ...rows));
}

function followFactory() {
  const box = document.getElementById("factory");
  fetch("/api/factory").then((r) => {
    if (r.status === 404) return null;  // no factory followed: nothing to show, ever
    setTimeout(followFactory, FACTORY_EVERY_MS);
    return r.ok ? r.json() : null;
  }).then((state) => { if (state) renderFactory(box, state); })
    .catch(() => setTimeout(followFactory, FACTORY_EVERY_MS));
}
followFactory();
