// Reads formation run logs with Foxglove's own TypeScript MCAP readers (docs/testing.md, "A real
// client"): @mcap/core's McapIndexedReader (summary CRC, chunk CRCs, statistics, message indexes)
// and McapStreamReader (the whole file, record by record, chunk CRCs), @mcap/nodejs's file
// reader, @mcap/support's decompression and protobuf descriptors (the foxglove.* channels decoded
// from the descriptors stored in the file, as the app does).
//
//   node check.mjs LOG.mcap INFO.json [LOG2.mcap INFO2.json ...]
//
// INFO.json is `formation info LOG --json`: its per-channel counts must equal the file's. Prints
// one JSON line per log ({log, ok, problems, ...}) and exits 0 if every log is ok, 1 if one is
// not, 2 on bad arguments.
//
// The /metrics rules are those of the open-source Foxglove Studio's JSON-schema parser
// (foxglove/studio packages/mcap-support/src/parseJsonSchema.ts, "parseJsonSchema"; Lichtblick
// keeps the same rule): one type per field, objects and arrays of them, strings without a
// contentEncoding other than base64. A log of format 1 breaks them (docs/logs.md, "Log
// formats"): its problems are listed under metrics.schema_problems, and not held against it.

import { existsSync, readFileSync } from "node:fs";
import { open } from "node:fs/promises";

import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers, protobufFromBinaryDescriptor } from "@mcap/support";

const SCALARS = new Set(["boolean", "string", "number", "integer"]);

// CRC-32 (IEEE, as MCAP's): node:zlib has crc32 only from node 20.15, Debian's node is older
const CRC_TABLE = Uint32Array.from({ length: 256 }, (_, n) => {
  let c = n;
  for (let k = 0; k < 8; k += 1) {
    c = c & 1 ? 0xedb88320 ^ (c >>> 1) : c >>> 1;
  }
  return c >>> 0;
});
function crc32(bytes) {
  let c = 0xffffffff;
  for (let i = 0; i < bytes.length; i += 1) {
    c = CRC_TABLE[(c ^ bytes[i]) & 0xff] ^ (c >>> 8);
  }
  return (c ^ 0xffffffff) >>> 0;
}

/** Every place where a JSON schema breaks Foxglove's rules (parseJsonSchema.ts). */
export function schemaProblems(schema, where = "") {
  const at = where === "" ? "root" : where;
  if (schema === null || typeof schema !== "object" || schema.type !== "object") {
    return [`${at}: expected "type": "object"`];
  }
  if (schema.properties === null || typeof schema.properties !== "object") {
    return [`${at}: an object without properties`];
  }
  const out = [];
  for (const [name, field] of Object.entries(schema.properties)) {
    const path = where === "" ? name : `${where}.${name}`;
    if (Array.isArray(field.oneOf)) {
      if (!field.oneOf.every((alt) => typeof alt.const === "number")) {
        out.push(`${path}: oneOf alternatives must have number values`);
      }
    } else if (field.type === "object") {
      out.push(...schemaProblems(field, path));
    } else if (field.type === "array") {
      const items = field.items ?? {};
      if (items.type === "object") {
        out.push(...schemaProblems(items, `${path}[]`));
      } else if (!SCALARS.has(items.type)) {
        out.push(`${path}[]: unsupported item type ${JSON.stringify(items.type)}`);
      } else if (items.contentEncoding !== undefined) {
        out.push(`${path}[]: contentEncoding on an array item`);
      }
    } else if (SCALARS.has(field.type)) {
      const enc = field.contentEncoding;
      if (enc !== undefined && !(field.type === "string" && enc === "base64")) {
        out.push(`${path}: unsupported contentEncoding ${JSON.stringify(enc)}`);
      }
    } else {
      out.push(`${path}: unsupported type ${JSON.stringify(field.type)}`);
    }
  }
  return out;
}

/** Every value of a message that is null or not of its field's one JSON type. */
export function valueProblems(schema, value, where = "root") {
  if (value === null) {
    return [`${where}: null`];
  }
  switch (schema.type) {
    case "object": {
      if (typeof value !== "object" || Array.isArray(value)) {
        return [`${where}: not an object`];
      }
      const out = [];
      for (const [name, v] of Object.entries(value)) {
        const sub = schema.properties[name];
        if (sub === undefined) {
          out.push(`${where}.${name}: not in the schema`);
        } else {
          out.push(...valueProblems(sub, v, `${where}.${name}`));
        }
      }
      return out;
    }
    case "array":
      if (!Array.isArray(value)) {
        return [`${where}: not an array`];
      }
      return value.flatMap((v, i) => valueProblems(schema.items, v, `${where}[${i}]`));
    case "boolean":
      return typeof value === "boolean" ? [] : [`${where}: not a boolean`];
    case "string":
      return typeof value === "string" ? [] : [`${where}: not a string`];
    case "integer":
      return Number.isInteger(value) ? [] : [`${where}: not an integer`];
    case "number":
      return typeof value === "number" ? [] : [`${where}: not a number`];
    default:
      return [`${where}: field of type ${JSON.stringify(schema.type)}`];
  }
}

const ns = (t) => BigInt(t.sec) * 1_000_000_000n + BigInt(t.nsec);
// foxglove.* protobuf timestamps are google.protobuf.Timestamp {seconds, nanos}
const pbNs = (t) => BigInt(t?.seconds ?? 0) * 1_000_000_000n + BigInt(t?.nanos ?? 0);

/** Reads the whole file as a stream, record by record, validating chunk CRCs. */
function streamCounts(bytes, decompressHandlers) {
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  reader.append(bytes);
  const counts = new Map();
  let messages = 0;
  for (let rec; (rec = reader.nextRecord()); ) {
    if (rec.type === "Message") {
      counts.set(rec.channelId, (counts.get(rec.channelId) ?? 0) + 1);
      messages += 1;
    }
  }
  return { counts, messages, done: reader.done() };
}

async function checkLog(path, info) {
  const problems = [];
  const result = { log: path, problems };
  const bytes = new Uint8Array(readFileSync(path));
  const decompressHandlers = await loadDecompressHandlers();

  // 1. the stream reader: every record from the magic to the footer
  try {
    const s = streamCounts(bytes, decompressHandlers);
    result.stream = { messages: s.messages, done: s.done };
    if (!s.done) {
      problems.push("stream reader: the file ended before its footer");
    }
  } catch (err) {
    problems.push(`stream reader: ${err.message}`);
  }

  // 2. the indexed reader: summary, statistics, chunk indexes, message indexes
  const handle = await open(path, "r");
  try {
    const reader = await McapIndexedReader.Initialize({
      readable: new FileHandleReadable(handle),
      decompressHandlers,
    });
    result.header = { library: reader.header.library, profile: reader.header.profile };
    let runMeta = {};
    for await (const m of reader.readMetadata({ name: "formation.run" })) {
      runMeta = Object.fromEntries(m.metadata);
    }
    const format = runMeta.format ?? "1";
    result.format = format;

    // the data section's CRC, where the writer stored one (0: none)
    if (reader.dataSectionCrc === undefined) {
      result.data_section_crc = "absent";
    } else {
      const crc = crc32(bytes.subarray(0, Number(reader.dataEndOffset)));
      result.data_section_crc = crc === reader.dataSectionCrc ? "match" : "mismatch";
      if (crc !== reader.dataSectionCrc) {
        problems.push(`data section CRC ${crc} != ${reader.dataSectionCrc} in DataEnd`);
      }
    }

    const topicOf = (id) => reader.channelsById.get(id)?.topic ?? `#${id}`;
    const statCounts = new Map(
      [...(reader.statistics?.channelMessageCounts ?? new Map())].map(([id, n]) => [id, Number(n)]),
    );
    const counts = new Map([...reader.channelsById.keys()].map((id) => [id, 0]));
    const decoders = new Map();
    const metrics = { messages: 0, message_problems: 0, first_problem: null };
    let clockProblems = 0;
    const clockProblem = (what) => {
      clockProblems += 1;
      if (clockProblems <= 3) {
        problems.push(`one clock: ${what}`);
      }
    };
    let metricsSchema = null;
    for (const [id, ch] of reader.channelsById) {
      const schema = reader.schemasById.get(ch.schemaId);
      if (ch.messageEncoding === "protobuf" && schema !== undefined) {
        decoders.set(id, protobufFromBinaryDescriptor(schema.data).lookupType(schema.name));
      }
      if (ch.topic === "/metrics") {
        metricsSchema = JSON.parse(new TextDecoder().decode(schema.data));
        metrics.schema = schema.name;
        metrics.schema_problems = schemaProblems(metricsSchema);
      }
    }
    const decoded = {};
    // readMessages validates every chunk's CRC (validateCrcs defaults to true)
    for await (const msg of reader.readMessages({ validateCrcs: true })) {
      counts.set(msg.channelId, (counts.get(msg.channelId) ?? 0) + 1);
      const topic = topicOf(msg.channelId);
      if (format !== "1" && msg.publishTime !== msg.logTime) {
        clockProblem(`${topic}: publish_time ${msg.publishTime} != log_time ${msg.logTime}`);
      }
      const type = decoders.get(msg.channelId);
      if (type !== undefined) {
        const obj = type.toObject(type.decode(msg.data), { defaults: true, longs: String });
        decoded[topic] = (decoded[topic] ?? 0) + 1;
        if (format !== "1") {
          const stamps =
            type.name === "Log"
              ? [pbNs(obj.timestamp)]
              : (obj.entities ?? []).map((e) => pbNs(e.timestamp));
          for (const s of stamps) {
            if (s !== msg.logTime) {
              clockProblem(`${topic}: a timestamp ${s} in a message of log time ${msg.logTime}`);
            }
          }
        }
      }
      if (topic === "/metrics" && metricsSchema !== null) {
        const m = JSON.parse(new TextDecoder().decode(msg.data));
        metrics.messages += 1;
        const bad = valueProblems(metricsSchema, m);
        if (bad.length > 0) {
          metrics.message_problems += 1;
          metrics.first_problem ??= `tick ${m.tick}: ${bad[0]}`;
        }
        if (format !== "1" && ns(m.timestamp) !== msg.logTime) {
          clockProblem(`/metrics tick ${m.tick}: timestamp != log time ${msg.logTime}`);
        }
      }
    }
    result.clock_problems = clockProblems;
    result.decoded = decoded;
    result.metrics = metrics;
    result.channels = reader.channelsById.size;
    result.chunks = reader.chunkIndexes.length;
    result.messages = [...counts.values()].reduce((a, b) => a + b, 0);

    // 3. the counts: message indexes, statistics, the stream, `formation info --json`
    const infoCounts = new Map(info.channels.map((c) => [c.topic, c.messages]));
    for (const [id, n] of counts) {
      const topic = topicOf(id);
      if (statCounts.get(id) !== n) {
        problems.push(`${topic}: ${n} messages, the statistics say ${statCounts.get(id)}`);
      }
      if (infoCounts.get(topic) !== n) {
        problems.push(`${topic}: ${n} messages, formation info says ${infoCounts.get(topic)}`);
      }
    }
    if (infoCounts.size !== counts.size) {
      problems.push(`${counts.size} channels, formation info lists ${infoCounts.size}`);
    }
    if (Number(reader.statistics?.messageCount ?? -1) !== result.messages) {
      problems.push(`statistics message count ${reader.statistics?.messageCount}`);
    }
    if (result.stream !== undefined && result.stream.messages !== result.messages) {
      problems.push(`stream reader: ${result.stream.messages} messages, indexes ${result.messages}`);
    }
    if (info.messages !== result.messages) {
      problems.push(`formation info says ${info.messages} messages, the file has ${result.messages}`);
    }

    // 4. /metrics within Foxglove's rules (format 2 on)
    if (metricsSchema === null) {
      problems.push("no /metrics channel");
    } else if (format !== "1") {
      for (const p of metrics.schema_problems) {
        problems.push(`/metrics schema: ${p}`);
      }
      if (metrics.message_problems > 0) {
        problems.push(
          `/metrics: ${metrics.message_problems} messages off their schema (${metrics.first_problem})`,
        );
      }
    }
  } catch (err) {
    problems.push(`indexed reader: ${err.message}`);
  } finally {
    await handle.close();
  }
  result.ok = problems.length === 0;
  return result;
}

async function main(args) {
  if (args.length === 0 || args.length % 2 !== 0) {
    console.error("usage: node check.mjs LOG.mcap INFO.json [LOG2.mcap INFO2.json ...]");
    return 2;
  }
  let ok = true;
  for (let i = 0; i < args.length; i += 2) {
    if (!existsSync(args[i])) {
      console.error(`check.mjs: ${args[i]}: no such file`);
      return 2;
    }
    let info;
    try {
      info = JSON.parse(readFileSync(args[i + 1], "utf8").trim().split("\n").at(-1));
    } catch (err) {
      console.error(`check.mjs: ${args[i + 1]}: not the JSON of formation info --json (${err.message})`);
      return 2;
    }
    const res = await checkLog(args[i], info);
    ok &&= res.ok;
    console.log(JSON.stringify(res));
  }
  return ok ? 0 : 1;
}

process.exitCode = await main(process.argv.slice(2));
