"""Where each process listens and connects: command line > zenoh file > built-in defaults
(DESIGN section 4), for the body, the brain, the service commands and the dashboard; and the
one-line messages of the service commands.  Pure: nothing is opened."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from robot_runtime.dashboard.app import DashboardOptions
from robot_runtime.dashboard.cli import add_dashboard_arguments
from robot_runtime.remote import body_cli, brain_cli
from robot_runtime.transport import certs
from robot_runtime.transport.link import (
    DEFAULT_ENDPOINT,
    LinkSettings,
    build_config,
    resolved_endpoints,
)
from robot_runtime.transport.messages import ack_words

FILE_PORT = 17611
FLAG = "tls/127.0.0.1:17612"


@pytest.fixture(scope="module")
def secure(tmp_path_factory: pytest.TempPathFactory) -> certs.SecureSet:
    # the port is never opened: these tests only build configs
    return certs.write_secure_set(
        tmp_path_factory.mktemp("set"), "127.0.0.1", FILE_PORT, "robots/small14"
    )


def _parse(add: object, argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(exit_on_error=False)
    add(parser)  # type: ignore[operator]
    return parser.parse_args(argv)


def _mode(settings: LinkSettings) -> str:
    mode = json.loads(build_config(settings).get_json("mode"))
    assert isinstance(mode, str)
    return mode


# ------------------------------------------------------------------------------ body


def test_body_listens_where_its_zenoh_file_says(secure: certs.SecureSet) -> None:
    args = _parse(body_cli.add_body_arguments, ["--zenoh-config", str(secure.configs["body"])])
    listen, connect = resolved_endpoints(body_cli.link_settings(args))
    assert listen == (secure.endpoint,) == (f"tls/127.0.0.1:{FILE_PORT}",)
    assert connect == ()


def test_body_listen_flag_wins_over_the_file(secure: certs.SecureSet) -> None:
    argv = ["--zenoh-config", str(secure.configs["body"]), "--listen", FLAG]
    settings = body_cli.link_settings(_parse(body_cli.add_body_arguments, argv))
    assert resolved_endpoints(settings)[0] == (FLAG,)


def test_body_without_flag_or_file_listens_on_loopback() -> None:
    settings = body_cli.link_settings(_parse(body_cli.add_body_arguments, []))
    assert resolved_endpoints(settings) == ((DEFAULT_ENDPOINT,), ())
    assert _mode(settings) == "peer"


def test_a_file_naming_no_listen_endpoint_gets_the_default_never_every_interface(
    tmp_path: Path,
) -> None:
    silent = tmp_path / "silent.json5"
    silent.write_text("{ transport: { link: { tx: { lease: 1000 } } } }")
    args = _parse(body_cli.add_body_arguments, ["--zenoh-config", str(silent)])
    assert resolved_endpoints(body_cli.link_settings(args))[0] == (DEFAULT_ENDPOINT,)
    # a file that says "nowhere" is obeyed
    nowhere = tmp_path / "nowhere.json5"
    nowhere.write_text("{ listen: { endpoints: [] } }")
    args = _parse(body_cli.add_body_arguments, ["--zenoh-config", str(nowhere)])
    assert resolved_endpoints(body_cli.link_settings(args))[0] == ()


# -------------------------------------------------------------------- brain, services


@pytest.mark.parametrize("add", [brain_cli.add_brain_arguments, brain_cli.add_service_arguments])
def test_connecting_commands_connect_where_their_zenoh_file_says(
    secure: certs.SecureSet, add: object
) -> None:
    # without the fix, --connect was required and argparse refused this command line
    args = _parse(add, ["--zenoh-config", str(secure.configs["brain"])])
    settings = brain_cli.link_settings(args)
    assert resolved_endpoints(settings) == ((), (secure.endpoint,))
    assert _mode(settings) == "client"


@pytest.mark.parametrize("add", [brain_cli.add_brain_arguments, brain_cli.add_service_arguments])
def test_connect_flag_wins_over_the_file(secure: certs.SecureSet, add: object) -> None:
    args = _parse(add, ["--zenoh-config", str(secure.configs["brain"]), "--connect", FLAG])
    assert resolved_endpoints(brain_cli.link_settings(args))[1] == (FLAG,)


@pytest.mark.parametrize("add", [brain_cli.add_brain_arguments, brain_cli.add_service_arguments])
def test_connecting_commands_default_to_the_bodys_default_endpoint(add: object) -> None:
    settings = brain_cli.link_settings(_parse(add, []))
    assert resolved_endpoints(settings) == ((), (DEFAULT_ENDPOINT,))
    assert _mode(settings) == "client"


def test_brain_robot_is_optional() -> None:
    args = _parse(brain_cli.add_brain_arguments, ["--scenario", "push_forward", "--enable"])
    assert args.robot is None and args.prefix is None


# ------------------------------------------------------------------------- dashboard


def test_dashboard_connects_where_its_zenoh_file_says(
    secure: certs.SecureSet, tmp_path: Path
) -> None:
    argv = ["--zenoh-config", str(secure.configs["dashboard"]), "--save", "x.rrd"]
    args = _parse(add_dashboard_arguments, argv)
    options = DashboardOptions(
        connect=args.connect, zenoh_config=args.zenoh_config, save_path=tmp_path / "x.rrd"
    )
    assert resolved_endpoints(options.link_settings())[1] == (secure.endpoint,)
    flagged = DashboardOptions(
        connect=FLAG, zenoh_config=args.zenoh_config, save_path=tmp_path / "x.rrd"
    )
    assert resolved_endpoints(flagged.link_settings())[1] == (FLAG,)
    plain = DashboardOptions(save_path=tmp_path / "x.rrd")
    assert resolved_endpoints(plain.link_settings())[1] == (DEFAULT_ENDPOINT,)


# -------------------------------------------------------------------------- messages


@pytest.mark.parametrize(
    ("ok", "text", "line"),
    [
        (
            False,
            "refused: the e-stop is latched (operator e-stop (service)); call clear_estop first",
            "enable: refused: the e-stop is latched (operator e-stop (service)); call "
            "clear_estop first",
        ),
        (True, "e-stop latched: torque off", "enable: ok: e-stop latched: torque off"),
        (False, "busy: too many calls queued", "enable: refused: busy: too many calls queued"),
        (True, "", "enable: ok"),
    ],
)
def test_a_service_line_says_its_verdict_once(ok: bool, text: str, line: str) -> None:
    assert brain_cli.service_line("enable", ok, text) == line


def test_ack_words_drop_only_a_leading_verdict() -> None:
    assert ack_words("refused: enable failed: bus down") == "enable failed: bus down"
    assert ack_words("  ok: fine ") == "fine"
    assert ack_words("tared over 100 samples: bias 0 N") == "tared over 100 samples: bias 0 N"


# ------------------------------------------------------------------ run (the operator)


def test_run_serves_where_its_zenoh_file_says(secure: certs.SecureSet) -> None:
    from robot_runtime import operator_run

    base = ["--hardware", "small14-dynamixel", "--zenoh-config", str(secure.configs["body"])]
    args = _parse(operator_run.add_run_arguments, base)
    assert resolved_endpoints(operator_run.link_settings(args))[0] == (secure.endpoint,)
    args = _parse(operator_run.add_run_arguments, [*base, "--listen", FLAG])
    assert resolved_endpoints(operator_run.link_settings(args))[0] == (FLAG,)
    args = _parse(operator_run.add_run_arguments, ["--hardware", "small14-dynamixel"])
    assert resolved_endpoints(operator_run.link_settings(args))[0] == (DEFAULT_ENDPOINT,)
