"""Asset readers and writers: builtin grooms, Cem Yuksel .hair, OBJ and USD meshes and curves, the Groom type."""
