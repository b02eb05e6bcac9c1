"""What a training run puts into a bag beyond the format (agent knowledge, not the
format's): the epoch metric field names (record ``quanser_im`` {``epoch_fields``: JSON
list}), the run's description (record ``quanser_im.run`` {``source``, ``content``: JSON}),
and reading a run's metrics back from its ``<agent>/metrics/epoch`` topic."""
import json

import yaml

from rl_agent.recording.format import BagError, first_line
from rl_agent.recording.reader import BagReader

QUANSER_RECORD = "quanser_im"
RUN_RECORD = "quanser_im.run"


def write_epoch_fields(writer, fields):
    """The metric field names of ``<agent>/metrics/epoch`` (``rl_agent.metrics.EPOCH_FIELDS``)."""
    writer.add_metadata(QUANSER_RECORD, {"epoch_fields": json.dumps(list(fields))})


def write_run_metadata(writer, source, content):
    """The run's description (e.g. its ``run.json``, any JSON-able value) and where it
    came from."""
    writer.add_metadata(RUN_RECORD, {"source": str(source),
                                     "content": json.dumps(content, sort_keys=True)})


def run_metadata(metadata):
    """(run description or None, epoch field names or None) from a bag's metadata
    records ({name: {key: value}}, e.g. :attr:`BagReader.metadata`); BagError naming the
    record when one is not what it writes."""
    run = metadata.get(RUN_RECORD, {}).get("content")
    fields = metadata.get(QUANSER_RECORD, {}).get("epoch_fields")
    fields = _json_record(QUANSER_RECORD, fields) if fields else None
    if fields is not None and not (isinstance(fields, list)
                                   and all(isinstance(f, str) for f in fields)):
        raise BagError(f"record {QUANSER_RECORD!r}: epoch_fields is not a list of names")
    return (_json_record(RUN_RECORD, run) if run else None,
            None if fields is None else tuple(fields))


def _json_record(name, text):
    try:
        return json.loads(text)
    except (ValueError, RecursionError) as error:
        raise BagError(f"record {name!r} is damaged (not JSON: {first_line(error)})") from None


def load_metadata_file(path):
    """The content of a JSON or YAML file (a dict, list or scalar); BagError if unreadable."""
    try:
        with open(path, encoding="utf-8") as handle:
            text = handle.read()
    except OSError as error:
        raise BagError(f"cannot read metadata file {path}: {error.strerror}") from None
    try:
        return json.loads(text) if path.endswith(".json") else yaml.safe_load(text)
    except (ValueError, yaml.YAMLError) as error:
        first = str(error).splitlines()[0]
        raise BagError(f"metadata file {path} is not valid JSON/YAML: {first}") from None


METRICS_TOPIC_SUFFIX = "/metrics/epoch"      # <agent>/metrics/epoch of the train node


def read_run_metrics(path):
    """(run description, epoch rows) of a bag recorded during a training run: the content
    of its ``quanser_im.run`` record (the run's run.json) and one {field: value} dict per
    message of its ``<agent>/metrics/epoch`` topic (Float64MultiArray; field names from
    the message's first dimension label, else the bag's ``epoch_fields``)."""
    with BagReader(path) as reader:
        reader.require_sound()
        try:
            description, fields = run_metadata(reader.metadata)
        except BagError as error:
            raise BagError(f"{path}: {error}; report on the run directory instead") from None
        if not isinstance(description, dict):
            raise BagError(f"{path} has no run description (record it with "
                           "-p metadata:=<run directory>/run.json)")
        topics = [t.name for t in reader.topics.values()
                  if t.name.endswith(METRICS_TOPIC_SUFFIX)
                  and t.type == "std_msgs/msg/Float64MultiArray"]
        if len(topics) > 1:
            raise BagError(f"{path} has several metrics topics ({', '.join(topics)})")
        rows = []
        if topics:
            decode = reader.decoder(topics[0])
            for message in reader.messages(topics):
                rows.append(_metrics_row(path, topics[0], decode, message, fields))
        return description, rows


def _metrics_row(path, topic, decode, message, fields):
    """{field: value} of one metrics message; BagError when it is not a metrics array."""
    try:
        values = decode(message.data)
        label = values.layout.dim[0].label if values.layout.dim else ""
        names = label.split(",") if label else fields or ()
        return dict(zip(names, (float(value) for value in values.data)))
    except Exception as error:  # noqa: BLE001 - the bag's bytes and schema: any failure
        raise BagError(f"{path}: the {topic} message logged at {message.log_time} ns is not "
                       f"a metrics array ({first_line(error)})") from None
