# openlamp link security of one robot (or the operator's laptop) when the base uses
# base_tls_password.yaml (docs/live_security.md).
#
#   /etc/openlamp/security.yaml      this file
#   /etc/openlamp/tls/ca.pem         the CA certificate: the robot checks the base with it
#   /etc/openlamp/robot.credentials  this robot's user:password, one line (chmod 600)
tls:
  ca: tls/ca.pem
  mutual: false
auth:
  credentials: robot.credentials
