"""Reads an MCAP file with the reference Python reader (the `mcap` package, not the Rust crate that
wrote it) and prints one JSON line: message counts per topic, the samples' sequence numbers as
first/last/gaps, and the metadata record names. Used by the system tests as an independent check."""

import json
import sys

from mcap.reader import make_reader


def main(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        counts, seqs, schemas, levels = {}, [], {}, set()
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = schema.name
            if schema.name == "foxglove.Log":
                log = json.loads(message.data)
                if not (isinstance(log["message"], str) and log["level"] in range(6) and "sec" in log["timestamp"]):
                    raise SystemExit(f"not a foxglove.Log message: {log}")
                levels.add(log["level"])
            if channel.topic == "/muscle_lab/samples":
                if schema.encoding != "jsonschema" or channel.message_encoding != "json":
                    raise SystemExit(f"unexpected encodings {schema.encoding}/{channel.message_encoding}")
                seqs.append(int(json.loads(message.data)["seq"]))
        metadata = [m.name for m in reader.iter_metadata()]
        gains = {m.name: m.metadata for m in reader.iter_metadata()}.get("gains")
    gaps = sum(1 for a, b in zip(seqs, seqs[1:]) if b != a + 1)
    print(json.dumps({"counts": counts, "first_seq": seqs[0] if seqs else None,
                      "last_seq": seqs[-1] if seqs else None, "gaps": gaps, "metadata": metadata,
                      "schemas": schemas, "log_levels": sorted(levels), "gains": gains}))


if __name__ == "__main__":
    main(sys.argv[1])
