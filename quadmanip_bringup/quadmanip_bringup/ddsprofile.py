"""Fast DDS XML profiles that reserve a subscription's reader queue when it is created.

Why (issue 10, docs/performance.md "Session 5: the reader queues reserved"): a keep-last ``depth``
subscription of rmw_fastrtps allocates the samples of its reader history on demand
(``PREALLOCATED_WITH_REALLOC``, 100 reserved) and never gives them back. A recorder that lags behind
for L messages of a topic keeps L samples (~700 B each here) for the rest of the run: its resident
size records the worst lag so far. Reserving ``depth`` samples at creation
(``resourceLimitsQos/allocated_samples``) moves that memory to the start, where it is bounded by the
configuration (``depth`` x topics) and does not grow with the lag.

How: rmw_fastrtps_cpp loads the data-reader profile whose ``profile_name`` is the subscription's
fully qualified ROS topic name (e.g. ``/sim/measurement``) from the file named by
``FASTRTPS_DEFAULT_PROFILES_FILE``, then applies the ROS QoS (history, depth, reliability, durability)
over it; ``allocated_samples`` is not a ROS QoS policy, so the profile's value stays. No other policy
is set here, so without ``RMW_FASTRTPS_USE_QOS_FROM_XML`` every other setting is rmw's own.

A user's own profiles file wins: :func:`user_profiles_file` finds it and the runner then reserves
nothing (Fast DDS reads one file; an XML file cannot include another).
"""
from __future__ import annotations

import re
from collections.abc import Mapping
from xml.sax.saxutils import quoteattr

#: the environment variables Fast DDS 2.x (Jazzy) and 3.x read the profiles file from
PROFILES_ENV = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
#: Fast DDS's own limit per reader is an int32; a reservation far above a ROS depth is a mistake
MAX_RESERVED = 1_000_000
_TOPIC = re.compile(r"^/[A-Za-z0-9_~/{}]*[A-Za-z0-9_}]$")


class ProfileError(ValueError):
    """An invalid reservation: names the topic and the value."""


def reader_reservation_xml(reserve: Mapping[str, int]) -> str:
    """A Fast DDS profiles document with one data-reader profile per topic of ``reserve``
    (fully qualified ROS name -> samples to reserve at creation, 1..MAX_RESERVED)."""
    if not reserve:
        raise ProfileError("no topic to reserve a reader queue for")
    profiles = []
    for topic, samples in sorted(reserve.items()):
        if not isinstance(topic, str) or not _TOPIC.match(topic) or "//" in topic:
            raise ProfileError(f"topic {topic!r}: a fully qualified ROS topic name (e.g. /sim/measurement) "
                               "is required")
        if not isinstance(samples, int) or isinstance(samples, bool) or not 1 <= samples <= MAX_RESERVED:
            raise ProfileError(f"topic {topic}: samples = {samples!r}: allowed an integer in [1, {MAX_RESERVED}]")
        profiles.append(
            f"    <data_reader profile_name={quoteattr(topic)}>\n"
            "      <topic><resourceLimitsQos>"
            f"<allocated_samples>{samples}</allocated_samples>"
            "</resourceLimitsQos></topic>\n"
            "    </data_reader>\n")
    return ('<?xml version="1.0" encoding="UTF-8"?>\n'
            '<!-- written by quadmanip (quadmanip_bringup/ddsprofile.py): reader queues reserved at creation -->\n'
            '<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">\n'
            "  <profiles>\n" + "".join(profiles) + "  </profiles>\n</dds>\n")


def user_profiles_file(env: Mapping[str, str]) -> str | None:
    """The profiles file the user named in ``env`` (either variable of :data:`PROFILES_ENV`), or None."""
    for name in PROFILES_ENV:
        if env.get(name):
            return env[name]
    return None
