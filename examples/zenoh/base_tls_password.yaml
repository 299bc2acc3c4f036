# openlamp link security of the base: TLS that proves the base to the robots and encrypts the link,
# plus user/password for the robots (docs/live_security.md). The robots use robot_tls_password.yaml.
#
#   /etc/openlamp/security.yaml      this file
#   /etc/openlamp/tls/ca.pem         the CA certificate
#   /etc/openlamp/tls/node.pem       the base's certificate
#   /etc/openlamp/tls/node-key.pem   the base's private key (chmod 600)
#   /etc/openlamp/users.txt          who may connect: one user:password a line (chmod 600)
tls:
  ca: tls/ca.pem
  certificate: tls/node.pem
  private_key: tls/node-key.pem
  # The robots hold no certificate here: the passwords say who they are.
  mutual: false
auth:
  dictionary: users.txt
# Read by the base only: who may send operator commands and snapshot requests (the certificate's
# common name, or the user name in users.txt). Each robot may publish only on its own keys, the
# robot whose certificate (or user) is named as in lamp base --robots (docs/live_security.md).
operators: [operator]
