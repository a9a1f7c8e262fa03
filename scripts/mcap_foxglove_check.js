// Usage (outside the checkout): npm install @mcap/core @mcap/support @foxglove/schemas ajv; node mcap_foxglove_check.js RUN/run.mcap
// docs/mcap.md says what it checked on a Fig 9 run.
// Read a run.mcap with the TypeScript reader Foxglove uses (@mcap/core + @mcap/support's decompressors) and
// check each channel: encoding, schema, every message JSON-parsed and validated against its own schema, and the
// foxglove.* channels against Foxglove's published JSON schemas (@foxglove/schemas/jsonschema).
const fs = require("fs");
const { McapIndexedReader } = require("@mcap/core");
const { loadDecompressHandlers } = require("@mcap/support");
const foxglove = require("@foxglove/schemas/jsonschema");
const Ajv = require("ajv");

async function main(path) {
  const fd = await fs.promises.open(path, "r");
  const readable = {
    size: async () => BigInt((await fd.stat()).size),
    read: async (offset, length) => {
      const buf = Buffer.alloc(Number(length));
      await fd.read(buf, 0, Number(length), Number(offset));
      return new Uint8Array(buf.buffer, buf.byteOffset, buf.byteLength);
    },
  };
  const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers: await loadDecompressHandlers() });
  const ajv = new Ajv({ strict: false, allErrors: true });
  const out = { chunks: reader.chunkIndexes.length, compression: [...new Set(reader.chunkIndexes.map(c => c.compression))],
                metadata: [], channels: {} };
  for (const m of reader.metadataIndexes) out.metadata.push(m.name);
  const own = {}, fox = {};
  for (const [id, ch] of reader.channelsById) {
    const schema = reader.schemasById.get(ch.schemaId);
    const data = JSON.parse(new TextDecoder().decode(schema.data));
    own[id] = ajv.compile(data);
    const short = schema.name.startsWith("foxglove.") ? schema.name.slice("foxglove.".length) : null;
    const known = short && foxglove[short];
    if (known) fox[id] = ajv.compile(known);
    out.channels[ch.topic] = { schema: schema.name, schemaEncoding: schema.encoding, messageEncoding: ch.messageEncoding,
      foxgloveWellKnown: short ? Boolean(known) : null, messages: 0, ownSchemaErrors: 0, foxgloveSchemaErrors: 0,
      declared: Number(reader.statistics.channelMessageCounts.get(id) ?? -1), firstError: null };
  }
  let last = -1n, total = 0, ordered = true;
  for await (const msg of reader.readMessages()) {
    const ch = reader.channelsById.get(msg.channelId);
    const o = out.channels[ch.topic];
    const body = JSON.parse(new TextDecoder().decode(msg.data));  // strict JSON: a NaN would throw here
    o.messages++; total++;
    if (msg.logTime < last) ordered = false;
    last = msg.logTime;
    if (!own[msg.channelId](body)) { o.ownSchemaErrors++; o.firstError ??= own[msg.channelId].errors; }
    if (fox[msg.channelId] && !fox[msg.channelId](body)) { o.foxgloveSchemaErrors++; o.firstError ??= fox[msg.channelId].errors; }
  }
  out.total = total;
  out.logTimeOrdered = ordered;
  out.startTime = String(reader.statistics.messageStartTime);
  out.endTime = String(reader.statistics.messageEndTime);
  console.log(JSON.stringify(out, null, 1));
  await fd.close();
}
main(process.argv[2]).catch(e => { console.error(e); process.exit(1); });
