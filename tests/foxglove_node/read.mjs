// Read a ubswarm recording with Foxglove's TypeScript MCAP reader and decode every message with its
// channel's schema: protobuf (Foxglove's well-known schemas, from the descriptor set in the file) and
// json (validated against its JSON Schema).  Prints one JSON summary on stdout; exits 1 on any failure.
//   node read.mjs FILE.mcap
import { readFile } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { loadDecompressHandlers } from "@mcap/support";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";
import Ajv2020 from "ajv/dist/2020.js";

const file = process.argv[2];
const bytes = await readFile(file);
const readable = {
  size: async () => BigInt(bytes.byteLength),
  read: async (offset, length) => bytes.subarray(Number(offset), Number(offset + length)),
};
const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers: await loadDecompressHandlers() });
const ajv = new Ajv2020({ strict: false, validateFormats: false });

const decoders = new Map(); // channel id -> (Uint8Array) => object
const validators = new Map(); // schema id -> ajv validator (one per schema: channels share them)
for (const [id, ch] of reader.channelsById) {
  const schema = reader.schemasById.get(ch.schemaId);
  if (ch.messageEncoding === "protobuf") {
    const set = descriptor.FileDescriptorSet.decode(schema.data);
    const type = protobuf.Root.fromDescriptor(set).lookupType(schema.name);
    decoders.set(id, (data) => type.toObject(type.decode(data), { longs: Number, enums: String, defaults: true }));
  } else if (ch.messageEncoding === "json") {
    if (!validators.has(schema.id)) {
      const js = JSON.parse(new TextDecoder().decode(schema.data));
      validators.set(schema.id, (js.$id && ajv.getSchema(js.$id)) || ajv.compile(js)); // same $id: one validator
    }
    const validate = validators.get(schema.id);
    decoders.set(id, (data) => {
      const obj = JSON.parse(new TextDecoder().decode(data));
      if (!validate(obj)) throw new Error(`${ch.topic}: ${ajv.errorsText(validate.errors)}`);
      return obj;
    });
  } else {
    decoders.set(id, (data) => data); // msgpack: kept verbatim, no schema
  }
}

const channels = {};
for (const [id, ch] of reader.channelsById) {
  const schema = reader.schemasById.get(ch.schemaId);
  channels[ch.topic] = { schema: schema?.name ?? "", encoding: ch.messageEncoding, kind: ch.metadata.get("ubswarm") ?? "",
                         messages: 0 };
}
const robots = new Set();
const frames = new Set();
const logs = [];
let messages = 0;
for await (const m of reader.readMessages()) {
  const ch = reader.channelsById.get(m.channelId);
  const obj = decoders.get(m.channelId)(m.data);
  messages += 1;
  channels[ch.topic].messages += 1;
  if (ch.topic === "/robots") for (const e of obj.entities) robots.add(e.id);
  if (ch.topic === "/tf" || ch.topic === "/sim/truth/tf") frames.add(obj.child_frame_id ?? obj.childFrameId);
  if (ch.topic === "/log" && logs.length < 5) logs.push(obj.message);
}
console.log(JSON.stringify({ messages, channels, robots: [...robots].sort(), frames: [...frames].sort(), logs }));
