/* Stand-in for the comm layer the fake command layer dlopens by bare name (tests only). */
int fake_comm_layer_present(void) { return 1; }
