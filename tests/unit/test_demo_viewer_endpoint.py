"""Where ``mavswarm demo`` points its viewer: the service's first listen endpoint."""

import pytest

from gcs.links.zenoh.config import BusConfig
from mavswarm.demo import viewer_endpoint


@pytest.mark.parametrize("listen, expected", [
    (("tcp/127.0.0.1:17447",), "tcp/127.0.0.1:17447"),
    (("tcp/0.0.0.0:17447", "tcp/127.0.0.1:9"), "tcp/127.0.0.1:17447"),
    (("tcp/[::]:7447",), "tcp/[::1]:7447"),
    (("tcp/192.168.1.20:7447",), "tcp/192.168.1.20:7447"),
])
def test_first_listen_endpoint_wildcard_to_loopback(listen, expected):
    assert viewer_endpoint(BusConfig(listen=listen)) == expected


def test_no_listen_endpoint_is_a_clear_error():
    with pytest.raises(ValueError, match="listens on no Zenoh endpoint"):
        viewer_endpoint(BusConfig(connect=("tcp/127.0.0.1:7447",)))
