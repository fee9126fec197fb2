// fkdrl ui: what the pages share. Plain JavaScript, nothing loaded from the network.
"use strict";

async function api(path, options) {
  const response = await fetch(path, Object.assign({credentials: "same-origin"}, options));
  if (!response.ok) {
    let detail = response.statusText;
    try { detail = (await response.json()).detail || detail; } catch (e) { /* not JSON */ }
    const err = new Error(detail);
    err.status = response.status;
    throw err;
  }
  return response.json();
}

function post(path, body) {
  return api(path, {method: "POST", headers: {"Content-Type": "application/json"},
                    body: JSON.stringify(body || {})});
}

function fmt(value, scale, digits) {
  if (value === null || value === undefined || !isFinite(value)) return "-";
  return (value * (scale || 1)).toFixed(digits === undefined ? 1 : digits);
}

function el(tag, attrs, text) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, v);
  if (text !== undefined) node.textContent = text;
  return node;
}

const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2"];
