# openlamp link security: mutual TLS (docs/live_security.md). The same file serves the base, every
# robot and the operator's laptop: each holds its own certificate under these names.
#
#   /etc/openlamp/security.yaml      this file
#   /etc/openlamp/tls/ca.pem         the fleet's CA certificate (the same on every node)
#   /etc/openlamp/tls/node.pem       this node's certificate, signed by the CA
#   /etc/openlamp/tls/node-key.pem   this node's private key (chmod 600)
#
#   lamp base  --listen tls/0.0.0.0:7447      --security /etc/openlamp/security.yaml -o OUT
#   lamp robot MISSION --robot a --connect tls/10.0.0.1:7447 --security /etc/openlamp/security.yaml
#
# Relative paths are taken from this file's folder.
tls:
  ca: tls/ca.pem
  certificate: tls/node.pem
  private_key: tls/node-key.pem
  # Both sides show a certificate of the CA: a peer without one is refused during the handshake.
  mutual: true
  # A robot checks that the base's certificate names the address it dials (its subjectAltName).
  verify_name: true
# Read by the base only: who may send operator commands and snapshot requests (the certificate's
# common name, or the user name in users.txt). Each robot may publish only on its own keys, the
# robot whose certificate (or user) is named as in lamp base --robots (docs/live_security.md).
operators: [operator]
