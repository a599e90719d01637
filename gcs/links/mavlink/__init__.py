"""MAVLink to each vehicle: the link, its telemetry decoding, its named errors, telemetry logs."""
