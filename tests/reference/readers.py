"""Independent readers of what fql writes: the Rerun SDK for .rrd files, mcap + mcap-ros2-support for .mcap.

  readers.py rrd PATH INDEX     one JSON object: per column of the recording viewed on timeline INDEX, the
                                number of rows holding a value and the last value
  readers.py mcap PATH [TOPIC]  one JSON object: the channels (topic, schema name and encoding, message
                                encoding), every decoded message of TOPIC (all topics if none), and the error
                                that ended reading early, if any (a file cut off by a crash)
  readers.py bag DIR            one JSON object: a rosbag2 bag directory as `rosbags` (an independent rosbag2
                                reader) opens it: per topic its type, the count the metadata gives and the
                                number of messages decoded, the bag's totals, and the first error, if any
"""
import json
import sys


def rrd(path, index):
    from rerun.experimental import RrdReader

    table = RrdReader(path).stream().collect().reader(index=index).to_arrow_table()
    out = {}
    for name in table.column_names:
        values = [v for v in table.column(name).to_pylist() if v is not None]
        out[name] = {"rows": len(values), "last": values[-1] if values else None}
    print(json.dumps(out, default=str))


def plain(value):
    """A decoded ROS 2 message as JSON-able data."""
    if hasattr(value, "__slots__"):
        return {k: plain(getattr(value, k)) for k in value.__slots__}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, float) and value != value:
        return "nan"
    return value


def mcap(path, topic=None):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    channels, messages, error, linear = {}, [], None, False
    with open(path, "rb") as f:
        try:
            read(make_reader(f, decoder_factories=[DecoderFactory()]), topic, channels, messages)
        except Exception as e:
            error = f"{type(e).__name__}: {e}"
    if error and not messages:
        # No summary to seek with (a file cut off by a crash): read it linearly, as `mcap recover` does.
        from mcap.stream_reader import StreamReader  # noqa: F401 (the linear reader's record source)
        from mcap.reader import NonSeekingReader

        linear, error = True, None
        with open(path, "rb") as f:
            try:
                read(NonSeekingReader(f, decoder_factories=[DecoderFactory()]), topic, channels, messages)
            except Exception as e:  # a truncated file ends with an error after its last complete chunk
                error = f"{type(e).__name__}: {e}"
    print(json.dumps({"channels": channels, "messages": messages, "error": error, "linear": linear}))


def read(reader, topic, channels, messages):
    for schema, channel, message, decoded in reader.iter_decoded_messages(topics=[topic] if topic else None, log_time_order=False):
        channels[channel.topic] = {
            "schema": schema.name, "schema_encoding": schema.encoding, "message_encoding": channel.message_encoding,
            "metadata": dict(channel.metadata),
        }
        messages.append({"topic": channel.topic, "log_time": message.log_time, "publish_time": message.publish_time,
                         "message": plain(decoded)})


def bag(path):
    from pathlib import Path
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    out = {"topics": {}, "error": None}
    try:
        # The standard types come from rosbags' Jazzy store; fql_msgs' from the definitions in the bag.
        with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            for c in reader.connections:
                out["topics"][c.topic] = {"type": c.msgtype, "metadata_count": c.msgcount, "decoded": 0}
            for connection, _, raw in reader.messages():
                reader.deserialize(raw, connection.msgtype)
                out["topics"][connection.topic]["decoded"] += 1
            out["message_count"] = reader.message_count
            out["duration_ns"] = reader.duration
    except Exception as e:
        out["error"] = f"{type(e).__name__}: {e}"
    print(json.dumps(out))


if __name__ == "__main__":
    {"rrd": rrd, "mcap": mcap, "bag": bag}[sys.argv[1]](*sys.argv[2:])
