// Reads a truss-deploy MCAP log the way Foxglove does, independently of the Python writer:
// @mcap/core's indexed reader (summary section, chunk indexes) and its streaming reader (every
// record in file order), zstd chunks through fzstd, and every message of every protobuf channel
// decoded with protobufjs from the FileDescriptorSet stored in the channel's schema.
//
//     node read_mcap.mjs FILE.mcap
//
// prints one JSON object: {"indexed": SUMMARY, "stream": SUMMARY, "statistics": ...}, where a
// SUMMARY is per topic the message count, schema name, encodings, first/last log time [ns, as a
// decimal string], the last message decoded (state topics) or its shape (scene, transforms), the
// /latch events, the metadata records, and the attachments (name, media type, times, size,
// sha256 and, for JSON, the parsed content: the Foxglove layout a log carries). Exit 1 (one line
// on stderr) when a file does not read or a message does not decode; exit 2 on bad usage.

import { createHash } from "node:crypto";
import { open } from "node:fs/promises";
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { decompress } from "fzstd";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";

const STATE_SCHEMAS = new Set(["truss.SectionState", "truss.RingState"]);

const decompressHandlers = {
  zstd: (buffer, decompressedSize) => {
    const out = decompress(buffer, new Uint8Array(Number(decompressedSize)));
    if (BigInt(out.byteLength) !== decompressedSize) {
      throw new Error(`zstd chunk: ${out.byteLength} bytes, the chunk record says ${decompressedSize}`);
    }
    return out;
  },
};

// protobufjs type for a schema record, as Foxglove's parseProtobufSchema builds it
function protobufType(schema) {
  if (schema.encoding !== "protobuf") {
    throw new Error(`schema ${schema.name}: encoding ${JSON.stringify(schema.encoding)}, not protobuf`);
  }
  const set = descriptor.FileDescriptorSet.decode(schema.data);
  const root = protobuf.Root.fromDescriptor(set);
  root.resolveAll();
  return root.lookupType(schema.name);
}

function timestampNs(stamp) {
  return BigInt(stamp.seconds ?? 0) * 1_000_000_000n + BigInt(stamp.nanos ?? 0);
}

function mismatches(stamped, logTime) {
  return stamped.filter((item) => timestampNs(item.timestamp) !== logTime).length;
}

// one pass over (schema, channel, message) triples, in any order -> SUMMARY
class Summary {
  constructor() {
    this.types = new Map(); // schema id -> protobufjs Type
    this.topics = {};
    this.latch = [];
    this.metadata = {};
    this.attachments = [];
  }

  addAttachment(record) {
    const entry = {
      name: record.name,
      media_type: record.mediaType,
      log_time_ns: record.logTime,
      create_time_ns: record.createTime,
      size: record.data.byteLength,
      sha256: createHash("sha256").update(record.data).digest("hex"),
    };
    if (record.mediaType === "application/json") entry.json = JSON.parse(new TextDecoder().decode(record.data));
    this.attachments.push(entry);
  }

  addMetadata(record) {
    if (record.name in this.metadata) throw new Error(`metadata record ${record.name} twice`);
    this.metadata[record.name] = Object.fromEntries(record.metadata);
  }

  addMessage(schema, channel, message) {
    if (channel.messageEncoding !== "protobuf") {
      throw new Error(`channel ${channel.topic}: message encoding ${channel.messageEncoding}, not protobuf`);
    }
    let type = this.types.get(schema.id);
    if (!type) {
      type = protobufType(schema);
      this.types.set(schema.id, type);
    }
    let decoded;
    try {
      decoded = type.toObject(type.decode(message.data), { defaults: true, longs: String });
    } catch (err) {
      throw new Error(`${channel.topic} at log time ${message.logTime}: ${err.message}`);
    }
    const t = message.logTime;
    let topic = this.topics[channel.topic];
    if (!topic) {
      topic = this.topics[channel.topic] = {
        schema: schema.name,
        schema_encoding: schema.encoding,
        message_encoding: channel.messageEncoding,
        count: 0,
        first_log_time_ns: t,
        last_log_time_ns: t,
      };
    }
    topic.count += 1;
    if (t < topic.first_log_time_ns) topic.first_log_time_ns = t;
    const last = t >= topic.last_log_time_ns;
    if (last) topic.last_log_time_ns = t;
    if (STATE_SCHEMAS.has(schema.name)) {
      topic.steps = (topic.steps ?? new Set()).add(decoded.step);
      if (last) topic.last = decoded;
    } else if (schema.name === "truss.LatchEvent") {
      this.latch.push({ log_time_ns: t, ...decoded });
    } else if (schema.name === "foxglove.SceneUpdate") {
      // every entity stamped with the message's log time (Foxglove places it by that stamp)
      topic.stamp_mismatches = (topic.stamp_mismatches ?? 0) + mismatches(decoded.entities, t);
      if (last) {
        topic.last = decoded.entities.map((e) => ({
          id: e.id,
          frame_id: e.frame_id,
          cylinders: e.cylinders.length,
          line_points: e.lines.map((l) => l.points.length),
        }));
      }
    } else if (schema.name === "foxglove.FrameTransforms") {
      topic.stamp_mismatches = (topic.stamp_mismatches ?? 0) + mismatches(decoded.transforms, t);
      if (last) {
        topic.last = decoded.transforms.map((tf) => ({
          parent_frame_id: tf.parent_frame_id,
          child_frame_id: tf.child_frame_id,
          x_m: tf.translation.x,
        }));
      }
    }
  }

  toJSON() {
    const topics = {};
    for (const name of Object.keys(this.topics).sort()) {
      const { steps, ...rest } = this.topics[name];
      if (steps) rest.steps_contiguous = steps.size === rest.count && [...steps].every((s) => s < rest.count);
      topics[name] = rest;
    }
    const latch = [...this.latch].sort((a, b) =>
      a.log_time_ns !== b.log_time_ns ? (a.log_time_ns < b.log_time_ns ? -1 : 1) : a.env - b.env || a.section - b.section,
    );
    const attachments = [...this.attachments].sort((a, b) => (a.name < b.name ? -1 : a.name > b.name ? 1 : 0));
    return { topics, latch, metadata: this.metadata, attachments };
  }
}

function fileReadable(handle) {
  return {
    size: async () => BigInt((await handle.stat()).size),
    read: async (offset, size) => {
      const buf = new Uint8Array(Number(size));
      const { bytesRead } = await handle.read(buf, 0, buf.byteLength, Number(offset));
      if (bytesRead !== buf.byteLength) throw new Error(`short read at ${offset}: ${bytesRead} of ${size} bytes`);
      return buf;
    },
  };
}

async function readIndexed(path) {
  const handle = await open(path, "r");
  try {
    const reader = await McapIndexedReader.Initialize({ readable: fileReadable(handle), decompressHandlers });
    const summary = new Summary();
    for await (const message of reader.readMessages({ validateCrcs: true })) {
      const channel = reader.channelsById.get(message.channelId);
      summary.addMessage(reader.schemasById.get(channel.schemaId), channel, message);
    }
    for await (const record of reader.readMetadata()) summary.addMetadata(record);
    for await (const record of reader.readAttachments({ validateCrcs: true })) summary.addAttachment(record);
    const st = reader.statistics;
    const statistics = st && {
      message_count: st.messageCount,
      chunk_count: st.chunkCount,
      metadata_count: st.metadataCount,
      attachment_count: st.attachmentCount,
      message_start_time_ns: st.messageStartTime,
      message_end_time_ns: st.messageEndTime,
      channel_message_counts: Object.fromEntries(
        [...st.channelMessageCounts].map(([id, n]) => [reader.channelsById.get(id).topic, n]),
      ),
    };
    return { summary, statistics };
  } finally {
    await handle.close();
  }
}

async function readStream(path) {
  const handle = await open(path, "r");
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  const schemas = new Map();
  const channels = new Map();
  const summary = new Summary();
  try {
    for await (const data of handle.createReadStream({ highWaterMark: 1 << 20 })) {
      reader.append(data);
      for (let record; (record = reader.nextRecord()); ) {
        if (record.type === "Schema") schemas.set(record.id, record);
        else if (record.type === "Channel") channels.set(record.id, record);
        else if (record.type === "Metadata") summary.addMetadata(record);
        else if (record.type === "Attachment") summary.addAttachment(record);
        else if (record.type === "Message") {
          const channel = channels.get(record.channelId);
          if (!channel) throw new Error(`message on channel ${record.channelId} before its channel record`);
          summary.addMessage(schemas.get(channel.schemaId), channel, record);
        }
      }
    }
  } finally {
    await handle.close();
  }
  if (!reader.done()) throw new Error(`truncated MCAP file: ${reader.bytesRemaining()} byte(s) after the last record`);
  return summary;
}

async function main(argv) {
  if (argv.length !== 1) {
    process.stderr.write("usage: node read_mcap.mjs FILE.mcap\n");
    return 2;
  }
  const [path] = argv;
  try {
    const { summary, statistics } = await readIndexed(path);
    const stream = await readStream(path);
    const out = { path, indexed: summary, stream, statistics };
    process.stdout.write(`${JSON.stringify(out, (_, v) => (typeof v === "bigint" ? v.toString() : v), 1)}\n`);
    return 0;
  } catch (err) {
    process.stderr.write(`error: ${path}: ${err.message}\n`);
    return 1;
  }
}

process.exitCode = await main(process.argv.slice(2));
