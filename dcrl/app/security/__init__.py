"""A secured deployment: a CA, a certificate and a password per role, and the Zenoh configs of a run's router and roles.

A secured run goes through one router, and every service is a client of it, so every message passes the router's
checks. Three layers, all zenoh's own (docs/security.md says what this package relies on):

- mutual TLS: the router accepts only TLS links whose client certificate was signed by the run's CA, and clients
  accept only a router whose certificate the CA signed for the host they dial;
- user and password (`transport/auth/usrpwd`): each role has a random password, the router holds the dictionary;
- access control (`access_control` on the router): each role is a subject identified by its certificate's common
  name AND its user name, and may send and receive only what its part of protocol/keys.py needs; everything else
  is denied.

Roles: `learner`, `curriculum`, `actor` (every actor shares one identity), `operator` (the launcher or a person's
tool: watches status, metrics and presence and may stop the run) and `monitor` (reads status and metrics, nothing
else).

The modules, each importing only those before it:

- `access`: the roles, their certificates' common names and user names, what each may do on the network
  (`role_grants`) and the router's access control derived from that (`access_control`).
- `certificates`: the CA (a new one, `make_ca`, or an existing one, `load_ca`) and the certificates it signs (`issue`).
- `folder`: the files of a secured run (`Files`) and how they are written (private or public).
- `zenoh_configs`: the router's and each role's zenoh config (`router_config`, `client_config`).
- `deployment`: `dcrl secure init`'s work: every file written (`init_secrets`), and what to copy where and how to
  start (`host_files`, `start_commands`).
"""
