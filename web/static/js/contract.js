// The server's contract, read from its OpenAPI document (`GET /api/v1/openapi.json`, generated
// from the Rust types) instead of restated here: the reference kinds with their fields, units and
// bounds, the control laws and their gains, and the values of every enum (statuses, muscles,
// roles, reasons). `contract()` fetches the document once per page; every other function is pure
// and takes the document, so node's test runner checks them without a network or a DOM.

/** The document's URL (public: no sign-in needed). */
export const OPENAPI_URL = '/api/v1/openapi.json';

let documentPromise = null;

/** The OpenAPI document, fetched once per page. */
export function contract() {
  documentPromise ||= fetch(OPENAPI_URL).then((response) => {
    if (!response.ok) throw new Error(`the API's contract (${OPENAPI_URL}) answered HTTP ${response.status}`);
    return response.json();
  });
  return documentPromise;
}

/** The schema named `name` under `components.schemas`, or null. */
export function schema(doc, name) {
  return (doc && doc.components && doc.components.schemas && doc.components.schemas[name]) || null;
}

/** A `$ref` (`#/components/schemas/X`) followed, else the schema itself. */
export function resolve(doc, node) {
  if (node && typeof node.$ref === 'string') {
    const name = node.$ref.split('/').pop();
    return schema(doc, name) || node;
  }
  return node;
}

/**
 * The values of the string enum `name` (e.g. `RunStatus`, `MuscleId`, `Role`, `Reason`), in the
 * document's order; [] when there is no such enum.
 */
export function enumValues(doc, name) {
  return enumOf(doc, schema(doc, name));
}

function enumOf(doc, node) {
  const s = resolve(doc, node);
  if (!s) return [];
  if (Array.isArray(s.enum)) return s.enum.filter((v) => typeof v === 'string');
  // A nullable enum: `oneOf: [{type: null}, {$ref}]`.
  for (const alt of s.oneOf || s.anyOf || []) {
    const values = enumOf(doc, alt);
    if (values.length) return values;
  }
  return [];
}

/** Units a field's name ends with (the API's convention: `_deg`, `_s`, `_psi`, `_hz`…), longest first. */
const SUFFIX_UNITS = [
  ['_deg_per_s', '°/s'], ['_psi_per_rad', 'psi/rad'], ['_nm_per_rad', 'N·m/rad'], ['_nm_s_per_rad', 'N·m·s/rad'],
  ['_rad_per_pa', 'rad/Pa'], ['_rad_s', 'rad/s'], ['_deg', '°'], ['_rad', 'rad'], ['_psi', 'psi'], ['_pa', 'Pa'],
  ['_hz', 'Hz'], ['_ms', 'ms'], ['_us', 'µs'], ['_s', 's'], ['_pct', '%'], ['_m3', 'm³'], ['_kg_m2', 'kg·m²'], ['_db', 'dB'],
];

/** The unit a field's name says it is in (`amplitude_deg` → `°`), or '' when it says none. */
export function unitFromName(name) {
  for (const [suffix, unit] of SUFFIX_UNITS) {
    if (name.endsWith(suffix) && name.length > suffix.length) return unit;
  }
  return '';
}

/** Whether a property's schema admits a value of `type` (`type` may be a string or a list). */
function admits(s, type) {
  return Array.isArray(s.type) ? s.type.includes(type) : s.type === type;
}

/**
 * One property of an object schema, as a form needs it: `{name, type ('number', 'integer',
 * 'list', 'enum', 'boolean' or 'string'), unit, required, description, min, max, exclusiveMin,
 * exclusiveMax, minItems, maxItems, values}` (bounds null when the schema has none).
 */
export function field(doc, name, property, required) {
  const s = resolve(doc, property) || {};
  const values = enumOf(doc, s);
  const list = admits(s, 'array');
  const numeric = list ? resolve(doc, s.items) || {} : s;
  const type = values.length ? 'enum' : list ? 'list' : admits(s, 'number') ? 'number'
    : admits(s, 'integer') ? 'integer' : admits(s, 'boolean') ? 'boolean' : 'string';
  const bound = (key) => (typeof numeric[key] === 'number' ? numeric[key] : null);
  return {
    name,
    type,
    unit: unitFromName(name),
    required: !!required,
    description: s.description || property.description || '',
    min: bound('minimum'),
    max: bound('maximum'),
    exclusiveMin: bound('exclusiveMinimum'),
    exclusiveMax: bound('exclusiveMaximum'),
    minItems: list && typeof s.minItems === 'number' ? s.minItems : null,
    maxItems: list && typeof s.maxItems === 'number' ? s.maxItems : null,
    values,
  };
}

/**
 * The variants of the tagged union `name` (a `oneOf` of objects, each with a one-value enum
 * `tag`): `[{kind, description, fields}]` in the document's order, the tag left out of `fields`
 * (required fields first).
 */
export function variants(doc, name, tag = 'kind') {
  const union = schema(doc, name);
  if (!union) return [];
  return (union.oneOf || union.anyOf || []).map((alt) => resolve(doc, alt)).flatMap((object) => {
    const properties = (object && object.properties) || {};
    const kind = enumOf(doc, properties[tag])[0];
    if (!kind) return [];
    const required = object.required || [];
    // Required fields first, in the order the type declares them (`required` keeps it; the
    // properties come sorted by name), then the optional ones.
    const rank = (n) => (required.includes(n) ? required.indexOf(n) : required.length);
    const fields = Object.entries(properties).filter(([n]) => n !== tag)
      .map(([n, property], i) => [rank(n), i, field(doc, n, property, required.includes(n))])
      .sort((a, b) => a[0] - b[0] || a[1] - b[1]).map(([, , f]) => f);
    return [{ kind, description: object.description || '', fields }];
  });
}

/** The reference kinds (`ReferenceSpec`): `[{kind, description, fields}]`. */
export function referenceKinds(doc) {
  return variants(doc, 'ReferenceSpec');
}

/** One reference kind by its name, or null. */
export function referenceKind(doc, kind) {
  return referenceKinds(doc).find((k) => k.kind === kind) || null;
}

/** The control laws (`ControllerSpec`): `[{kind, description, gains, options}]`; gains are the numeric fields. */
export function controlLaws(doc) {
  return variants(doc, 'ControllerSpec').map(({ kind, description, fields }) => ({
    kind,
    description,
    gains: fields.filter((f) => f.type === 'number' || f.type === 'integer'),
    options: fields.filter((f) => f.type === 'enum'),
  }));
}

/** Each law's gain names: `{pi: ['kp', 'ki'], pi_ff: [...]}`. */
export function lawGains(doc) {
  return Object.fromEntries(controlLaws(doc).map((law) => [law.kind, law.gains.map((g) => g.name)]));
}

/** The properties of the object schema `name` as fields (e.g. the metrics a run may have). */
export function objectFields(doc, name) {
  const s = resolve(doc, schema(doc, name));
  if (!s || !s.properties) return [];
  const required = new Set(s.required || []);
  return Object.entries(s.properties).map(([n, property]) => field(doc, n, property, required.has(n)));
}

/**
 * The values each filter of `GET /api/v1/runs` may take, for the runs page's selects: the muscles,
 * the control laws plus `none` (open-loop runs, as the endpoint documents), the reference kinds
 * and the run statuses.
 */
export function runFilters(doc) {
  return {
    muscle: enumValues(doc, 'MuscleId'),
    controller: [...controlLaws(doc).map((l) => l.kind), 'none'],
    reference: referenceKinds(doc).map((k) => k.kind),
    status: enumValues(doc, 'RunStatus'),
  };
}
